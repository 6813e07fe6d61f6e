//! Writing a drive in the KITTI odometry (+ SemanticKITTI poses) or KITTI-360 layout.

use crate::sensors::{t_cam0_from_velo, FisheyeCamera, Intrinsics, CAM2_OFFSET_M};
use liploc_core::Result;
use liploc_io::atomic::write_atomic;
use nalgebra::{Matrix3x4, Matrix4};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    Kitti,
    Kitti360,
    /// One ROS 2 bag (MCAP) per sequence, `<out>/<sequence>.mcap` (crate::rosbag).
    Rosbag,
}

liploc_core::named!(
    Layout,
    "layout",
    Kitti => "kitti": "sequences/XX/{velodyne,image_2,calib.txt,times.txt} + poses/XX.txt",
    Kitti360 => "kitti360": "data_3d_raw, data_2d_raw, data_poses, calibration",
    Rosbag => "rosbag": "<out>/<sequence>.mcap: a ROS 2 bag (MCAP) with PointCloud2, Image, CameraInfo, odometry and tf, as a car records it",
);

/// C's `%e` with 9 decimals (`1.234567890e+01`), as the KITTI files are written.
pub fn c_exp(v: f64) -> String {
    let s = format!("{v:.9e}");
    let (mantissa, exp) = s.split_once('e').expect("{:e} has an exponent");
    let exp: i32 = exp.parse().expect("integer exponent");
    format!(
        "{mantissa}e{}{:02}",
        if exp < 0 { '-' } else { '+' },
        exp.abs()
    )
}

fn row_line(m: &Matrix3x4<f64>) -> String {
    let mut v = Vec::with_capacity(12);
    for r in 0..3 {
        for c in 0..4 {
            v.push(c_exp(m[(r, c)]));
        }
    }
    v.join(" ")
}

fn top3x4(m: &Matrix4<f64>) -> Matrix3x4<f64> {
    m.fixed_view::<3, 4>(0, 0).into_owned()
}

/// Where one frame's files go.
pub fn frame_paths(layout: Layout, root: &Path, seq: &str, index: u64) -> (PathBuf, PathBuf) {
    match layout {
        // A bag's frames are staged in the KITTI layout first.
        Layout::Kitti | Layout::Rosbag => {
            let dir = root
                .join("sequences")
                .join(liploc_datasets::kitti_sequence_name(seq));
            (
                dir.join(format!("velodyne/{index:06}.bin")),
                dir.join(format!("image_2/{index:06}.png")),
            )
        }
        Layout::Kitti360 => {
            let drive = liploc_datasets::kitti360_drive_name(seq);
            (
                root.join(format!(
                    "data_3d_raw/{drive}/velodyne_points/data/{index:010}.bin"
                )),
                root.join(format!(
                    "data_2d_raw/{drive}/image_00/data_rect/{index:010}.png"
                )),
            )
        }
    }
}

/// Where one frame's fisheye images go (KITTI-360): `image_02` (left), `image_03` (right).
pub fn fisheye_paths(root: &Path, seq: &str, index: u64) -> [PathBuf; 2] {
    let drive = liploc_datasets::kitti360_drive_name(seq);
    ["image_02", "image_03"]
        .map(|c| root.join(format!("data_2d_raw/{drive}/{c}/data_rgb/{index:010}.png")))
}

pub fn scan_bytes(points: &[[f32; 4]]) -> Vec<u8> {
    let mut out = Vec::with_capacity(points.len() * 16);
    for p in points {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

pub fn png_bytes(rgb: &[u8], width: u32, height: u32) -> Vec<u8> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Sub,
    )
    .write_image(rgb, width, height, image::ExtendedColorType::Rgb8)
    .expect("encoding to memory");
    out
}

/// Per-sequence files: calibration, timestamps, poses.
pub struct SequenceFiles<'a> {
    pub layout: Layout,
    pub root: &'a Path,
    pub seq: &'a str,
    pub intrinsics: Intrinsics,
    /// Frame numbers written.
    pub indices: &'a [u64],
    pub timestamps_s: &'a [f64],
    /// `world_from_velo` of each frame.
    pub world_from_velo: &'a [Matrix4<f64>],
    /// Frames (by position) written without a pose (KITTI-360 only).
    pub without_pose: &'a [bool],
    /// KITTI-360 only: the fisheye cameras, whose calibration files are written.
    pub fisheyes: Option<[FisheyeCamera; 2]>,
}

fn kitti360_time(seconds: f64) -> String {
    // The drive "starts" at 2013-05-28 08:00:00; frames are seconds after that.
    let total_ns = (seconds * 1e9).round() as u64;
    let (s, ns) = (total_ns / 1_000_000_000, total_ns % 1_000_000_000);
    format!(
        "2013-05-28 {:02}:{:02}:{:02}.{ns:09}",
        8 + s / 3600,
        (s / 60) % 60,
        s % 60
    )
}

pub fn write_sequence_files(f: &SequenceFiles) -> Result<()> {
    let tr = t_cam0_from_velo();
    let velo_from_cam0 = tr.try_inverse().expect("rigid");
    match f.layout {
        Layout::Kitti | Layout::Rosbag => {
            let dir = f
                .root
                .join("sequences")
                .join(liploc_datasets::kitti_sequence_name(f.seq));
            let k = f.intrinsics;
            let p = |b: [f64; 3]| row_line(&k.projection(b));
            // Cameras 0..3 of the KITTI rig: 0 and 1 grey (0.54 m baseline), 2 and 3 colour.
            let calib = format!(
                "P0: {}\nP1: {}\nP2: {}\nP3: {}\nTr: {}\n",
                p([0.0, 0.0, 0.0]),
                p([-0.54, 0.0, 0.0]),
                p(CAM2_OFFSET_M),
                p([-0.47, 0.0, 0.0]),
                row_line(&top3x4(&tr))
            );
            write_atomic(&dir.join("calib.txt"), calib.as_bytes())?;
            let times: String = f.timestamps_s.iter().map(|t| c_exp(*t) + "\n").collect();
            write_atomic(&dir.join("times.txt"), times.as_bytes())?;
            // Camera-0 poses relative to the first camera-0 frame (KITTI convention).
            let first_inv = (f.world_from_velo[0] * velo_from_cam0)
                .try_inverse()
                .expect("rigid");
            let poses: String = f
                .world_from_velo
                .iter()
                .map(|w| row_line(&top3x4(&(first_inv * w * velo_from_cam0))) + "\n")
                .collect();
            std::fs::create_dir_all(f.root.join("poses"))
                .map_err(|e| liploc_core::Error::io(f.root, e))?;
            write_atomic(
                &f.root.join("poses").join(format!(
                    "{}.txt",
                    liploc_datasets::kitti_sequence_name(f.seq)
                )),
                poses.as_bytes(),
            )?;
            write_atomic(&dir.join("poses.txt"), poses.as_bytes())?;
        }
        Layout::Kitti360 => {
            let drive = liploc_datasets::kitti360_drive_name(f.seq);
            let k = f.intrinsics;
            let calib_dir = f.root.join("calibration");
            let perspective = format!(
                "calib_time: synthetic\nS_00: {w} {h}\nP_rect_00: {}\nS_rect_00: {w} {h}\n",
                row_line(&k.projection([0.0; 3])),
                w = c_exp(k.width as f64),
                h = c_exp(k.height as f64)
            );
            write_atomic(&calib_dir.join("perspective.txt"), perspective.as_bytes())?;
            // The synthetic pose frame is the Velodyne frame (documented in synth.json).
            write_atomic(
                &calib_dir.join("calib_cam_to_velo.txt"),
                (row_line(&top3x4(&velo_from_cam0)) + "\n").as_bytes(),
            )?;
            let mut cam_to_pose = format!("image_00: {}\n", row_line(&top3x4(&velo_from_cam0)));
            for camera in f.fisheyes.iter().flatten() {
                let c = &camera.calibration;
                cam_to_pose += &format!(
                    "{}: {}\n",
                    c.camera_name,
                    row_line(&top3x4(&camera.velo_from_cam))
                );
                write_atomic(
                    &calib_dir.join(format!("{}.yaml", c.camera_name)),
                    c.to_yaml().as_bytes(),
                )?;
            }
            write_atomic(
                &calib_dir.join("calib_cam_to_pose.txt"),
                cam_to_pose.as_bytes(),
            )?;
            let poses: String = f
                .indices
                .iter()
                .zip(f.world_from_velo)
                .zip(f.without_pose)
                .filter(|(_, &skip)| !skip)
                .map(|((i, w), _)| format!("{i} {}\n", row_line(&top3x4(w))))
                .collect();
            write_atomic(
                &f.root.join(format!("data_poses/{drive}/poses.txt")),
                poses.as_bytes(),
            )?;
            // timestamps.txt has a line for every frame number from 0.
            let last = *f.indices.last().unwrap_or(&0);
            let first_t = f.timestamps_s.first().copied().unwrap_or(0.0);
            let first_i = *f.indices.first().unwrap_or(&0);
            let times: String = (0..=last)
                .map(|i| kitti360_time(first_t + (i as f64 - first_i as f64).max(0.0) * 0.1) + "\n")
                .collect();
            let times_path = f.root.join(format!(
                "data_3d_raw/{drive}/velodyne_points/timestamps.txt"
            ));
            write_atomic(&times_path, times.as_bytes())?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_styles_and_palettes_are_named_once() {
        liploc_core::names::assert_names_round_trip::<Layout>();
        liploc_core::names::assert_names_round_trip::<crate::town::Style>();
        liploc_core::names::assert_names_round_trip::<crate::town::Palette>();
    }

    #[test]
    fn c_style_exponent() {
        assert_eq!(c_exp(1.0), "1.000000000e+00");
        assert_eq!(c_exp(-0.00123), "-1.230000000e-03");
        assert_eq!(c_exp(0.0), "0.000000000e+00");
        assert_eq!(c_exp(718.856), "7.188560000e+02");
        assert_eq!(kitti360_time(3723.5), "2013-05-28 09:02:03.500000000");
    }
}
