//! A synthetic drive written as a robot records it: one ROS 2 bag (MCAP storage) per
//! sequence, with the topics a car with a Velodyne and a camera publishes.
//!
//! - `/velodyne_points` `sensor_msgs/PointCloud2` at 10 Hz in frame `velodyne`, in the
//!   layout of velodyne_pointcloud's XYZIRT points (x, y, z, intensity float32, ring
//!   uint16, time float32; 32-byte points with padding);
//! - `/camera/image_raw` (`sensor_msgs/Image`, bgr8) or `/camera/image_raw/compressed`
//!   (`CompressedImage`, PNG or JPEG) in frame `camera` at 20 Hz, twice the LiDAR's rate:
//!   7 ms after each scan (the two sensors' clocks are not in step) and half way to the
//!   next, with `/camera/camera_info`;
//! - `/odom` `nav_msgs/Odometry` of `base_link` in `odom` and the same on `/tf`, at 50 Hz;
//! - `/tf_static`: `map -> odom` (where the drive started in the town: a prior map's
//!   frame, shared by every drive of the town), `base_link -> velodyne` (1.73 m up,
//!   KITTI's mounting height) and `velodyne -> camera` (KITTI's extrinsic).
//!
//! The scans and images are those of the KITTI layout of the same drive, frame for frame
//! (written first to a staging folder and read back), so the two layouts can be compared.

use crate::sensors::{t_cam0_from_velo, Intrinsics};
use liploc_core::{Error, Result};
use liploc_rosbag::msg::{
    CameraInfo, CompressedImage, Header2, Image, Odometry, PointCloud2, PointField, Pose,
    PoseWithCovariance, Quaternion, RegionOfInterest, TfMessage, Time, TransformStamped,
    TwistWithCovariance, Vector3,
};
use liploc_rosbag::write::BagWriter;
use nalgebra::{Isometry3, Matrix4, Rotation3, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// How the bag carries camera images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BagCamera {
    #[default]
    Raw,
    Png,
    Jpeg,
}

liploc_core::named!(
    BagCamera,
    "bag camera encoding",
    Raw => "raw": "sensor_msgs/Image, bgr8, on /camera/image_raw",
    Png => "png": "sensor_msgs/CompressedImage, PNG, on /camera/image_raw/compressed",
    Jpeg => "jpeg": "sensor_msgs/CompressedImage, JPEG quality 95, on /camera/image_raw/compressed",
);

/// Seconds of ROS time at the drive's first frame (2023-11-14, as a recording has).
pub const EPOCH_S: i64 = 1_700_000_000;
/// The camera's stamps trail the scans' by this much.
pub const CAMERA_OFFSET_NS: i64 = 7_000_000;
/// Odometry and /tf samples per scan (50 Hz against 10 Hz).
pub const POSES_PER_SCAN: usize = 5;
/// `base_link -> velodyne`: the LiDAR 1.73 m above the base.
pub const VELODYNE_HEIGHT_M: f64 = 1.73;

pub const LIDAR_TOPIC: &str = "/velodyne_points";
pub const IMAGE_TOPIC: &str = "/camera/image_raw";
pub const COMPRESSED_TOPIC: &str = "/camera/image_raw/compressed";
pub const INFO_TOPIC: &str = "/camera/camera_info";

fn header(ns: i64, frame: &str) -> Header2 {
    Header2 {
        stamp: Time::from_ns(ns),
        frame_id: frame.into(),
    }
}

fn ros_pose(iso: &Isometry3<f64>) -> Pose {
    let t = iso.translation.vector;
    let q = iso.rotation;
    Pose {
        position: Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        },
        orientation: Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        },
    }
}

fn isometry(m: &Matrix4<f64>) -> Isometry3<f64> {
    let r = Rotation3::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
    Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

fn transform(
    ns: i64,
    parent: &str,
    child: &str,
    iso: &Isometry3<f64>,
) -> TransformStamped<Header2> {
    TransformStamped {
        header: header(ns, parent),
        child_frame_id: child.into(),
        transform: ros_pose(iso),
    }
}

/// A scan as velodyne_pointcloud publishes it: XYZIRT, 32 bytes a point.
pub fn velodyne_cloud(points: &[[f32; 4]], ns: i64) -> PointCloud2<Header2> {
    let field = |name: &str, offset: u32, datatype: u8| PointField {
        name: name.into(),
        offset,
        datatype,
        count: 1,
    };
    let mut data = vec![0u8; points.len() * 32];
    for (p, out) in points.iter().zip(data.chunks_exact_mut(32)) {
        for (k, v) in p[..3].iter().enumerate() {
            out[4 * k..4 * k + 4].copy_from_slice(&v.to_le_bytes());
        }
        out[16..20].copy_from_slice(&p[3].to_le_bytes());
        // The beam from the elevation (the HDL-64E's 64 beams over +2 to -24.9 deg),
        // ring 0 the lowest as the driver numbers them; the time from the azimuth over
        // one 0.1 s sweep.
        let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt().max(1e-6);
        let elevation = (p[2] / r).asin().to_degrees();
        let ring = ((elevation + 24.9) / 26.9 * 63.0).round().clamp(0.0, 63.0) as u16;
        let azimuth = p[1].atan2(p[0]);
        let time = -0.1 * (azimuth + std::f32::consts::PI) / (2.0 * std::f32::consts::PI);
        out[20..22].copy_from_slice(&ring.to_le_bytes());
        out[24..28].copy_from_slice(&time.to_le_bytes());
    }
    PointCloud2 {
        header: header(ns, "velodyne"),
        height: 1,
        width: points.len() as u32,
        fields: vec![
            field("x", 0, 7),
            field("y", 4, 7),
            field("z", 8, 7),
            field("intensity", 16, 7),
            field("ring", 20, 4),
            field("time", 24, 7),
        ],
        is_bigendian: false,
        point_step: 32,
        row_step: 32 * points.len() as u32,
        data,
        is_dense: true,
    }
}

/// What one sequence's bag is made of.
pub struct BagDrive<'a> {
    /// The staging KITTI root the frames were written to.
    pub kitti_root: &'a Path,
    pub seq: &'a str,
    pub indices: &'a [u64],
    pub timestamps_s: &'a [f64],
    pub world_from_velo: &'a [Matrix4<f64>],
    pub intrinsics: Intrinsics,
    pub camera: BagCamera,
    /// The camera image (RGB8) half way between frame `pos` and the next.
    pub render_between: &'a (dyn Fn(usize) -> Result<Vec<u8>> + 'a),
}

fn decode_png(path: &Path) -> Result<image::RgbImage> {
    let bytes = liploc_io::error::read_file(path)?;
    image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
        .map(|i| i.into_rgb8())
        .map_err(|e| Error::invalid(path, format!("cannot decode PNG: {e}")))
}

fn camera_message(
    img: &image::RgbImage,
    ns: i64,
    how: BagCamera,
) -> Result<(&'static str, Vec<u8>)> {
    let h = header(ns, "camera");
    Ok(match how {
        BagCamera::Raw => {
            let data: Vec<u8> = img.pixels().flat_map(|p| [p[2], p[1], p[0]]).collect();
            let msg = Image {
                header: h,
                height: img.height(),
                width: img.width(),
                encoding: "bgr8".into(),
                is_bigendian: 0,
                step: img.width() * 3,
                data,
            };
            (IMAGE_TOPIC, liploc_rosbag::wire::to_cdr(&msg))
        }
        BagCamera::Png | BagCamera::Jpeg => {
            let mut data = Vec::new();
            let mut cursor = std::io::Cursor::new(&mut data);
            let format = if how == BagCamera::Png {
                img.write_to(&mut cursor, image::ImageFormat::Png)
                    .map_err(|e| Error::Usage(format!("PNG encoding: {e}")))?;
                "rgb8; png compressed bgr8"
            } else {
                image::codecs::jpeg::JpegEncoder::new_with_quality(&mut cursor, 95)
                    .encode_image(img)
                    .map_err(|e| Error::Usage(format!("JPEG encoding: {e}")))?;
                "rgb8; jpeg compressed bgr8"
            };
            let msg = CompressedImage {
                header: h,
                format: format.into(),
                data,
            };
            (COMPRESSED_TOPIC, liploc_rosbag::wire::to_cdr(&msg))
        }
    })
}

/// Write `out` (a `.mcap`) from the drive's KITTI-layout frames.
pub fn write_bag(d: &BagDrive<'_>, out: &Path) -> Result<()> {
    let mut bag = BagWriter::create(out)?;
    bag.topic(LIDAR_TOPIC, "sensor_msgs/msg/PointCloud2")?;
    match d.camera {
        BagCamera::Raw => bag.topic(IMAGE_TOPIC, "sensor_msgs/msg/Image")?,
        _ => bag.topic(COMPRESSED_TOPIC, "sensor_msgs/msg/CompressedImage")?,
    }
    bag.topic(INFO_TOPIC, "sensor_msgs/msg/CameraInfo")?;
    bag.topic("/odom", "nav_msgs/msg/Odometry")?;
    bag.topic("/tf", "tf2_msgs/msg/TFMessage")?;
    bag.topic("/tf_static", "tf2_msgs/msg/TFMessage")?;

    let ns_of = |t: f64| EPOCH_S * 1_000_000_000 + (t * 1e9).round() as i64;
    let start = ns_of(d.timestamps_s[0]);
    let base_from_velo = Isometry3::translation(0.0, 0.0, VELODYNE_HEIGHT_M);
    let velo_from_camera = isometry(&t_cam0_from_velo().try_inverse().expect("rigid"));
    let map_from_odom = isometry(&d.world_from_velo[0]) * base_from_velo.inverse();
    let statics = TfMessage {
        transforms: vec![
            transform(start, "map", "odom", &map_from_odom),
            transform(start, "base_link", "velodyne", &base_from_velo),
            transform(start, "velodyne", "camera", &velo_from_camera),
        ],
    };
    bag.write("/tf_static", start as u64, &statics)?;

    // The odom frame is the base at the first frame; base_link = velodyne lowered.
    let odom_from_map = map_from_odom.inverse();
    let odom_from_base =
        |k: usize| odom_from_map * isometry(&d.world_from_velo[k]) * base_from_velo.inverse();
    let k = d.intrinsics;
    for (pos, &index) in d.indices.iter().enumerate() {
        let ns = ns_of(d.timestamps_s[pos]);
        let mut messages: Vec<(i64, &str, Vec<u8>)> = Vec::new();
        // Poses between this scan and the next, interpolated (the last frame's alone).
        let next = (pos + 1 < d.indices.len())
            .then(|| (ns_of(d.timestamps_s[pos + 1]), odom_from_base(pos + 1)));
        let here = odom_from_base(pos);
        for s in 0..POSES_PER_SCAN {
            let (t, pose) = match next {
                Some((t1, p1)) => {
                    let f = s as f64 / POSES_PER_SCAN as f64;
                    let t = ns + ((t1 - ns) as f64 * f).round() as i64;
                    let f = (t - ns) as f64 / (t1 - ns) as f64;
                    (t, here.lerp_slerp(&p1, f))
                }
                None if s == 0 => (ns, here),
                None => break,
            };
            let odom = Odometry {
                header: header(t, "odom"),
                child_frame_id: "base_link".into(),
                pose: PoseWithCovariance {
                    pose: ros_pose(&pose),
                    covariance: [[0.0; 6]; 6],
                },
                twist: TwistWithCovariance::default(),
            };
            messages.push((t, "/odom", liploc_rosbag::wire::to_cdr(&odom)));
            let tf = TfMessage {
                transforms: vec![transform(t, "odom", "base_link", &pose)],
            };
            messages.push((t, "/tf", liploc_rosbag::wire::to_cdr(&tf)));
        }
        let (scan_path, image_path) =
            crate::layout::frame_paths(crate::layout::Layout::Kitti, d.kitti_root, d.seq, index);
        let scan = liploc_datasets::read_scan(&scan_path)?;
        // The LiDAR driver's message leaves the sensor a little after its stamp.
        messages.push((
            ns + 1_000_000,
            LIDAR_TOPIC,
            liploc_rosbag::wire::to_cdr(&velodyne_cloud(&scan.points, ns)),
        ));
        let img = decode_png(&image_path)?;
        let cam_ns = ns + CAMERA_OFFSET_NS;
        let mut images = vec![(cam_ns, img)];
        // The camera runs at twice the LiDAR's rate: another image half way to the next
        // scan, from the rig half way there.
        if let Some((t1, _)) = next {
            let rgb = (d.render_between)(pos)?;
            let between = image::RgbImage::from_raw(k.width, k.height, rgb)
                .expect("the renderer's image size");
            images.push(((ns + t1) / 2 + CAMERA_OFFSET_NS, between));
        }
        for (cam_ns, img) in images {
            let (topic, bytes) = camera_message(&img, cam_ns, d.camera)?;
            messages.push((cam_ns + 1_000_000, topic, bytes));
            let info = camera_info(&k, cam_ns);
            messages.push((
                cam_ns + 1_000_000,
                INFO_TOPIC,
                liploc_rosbag::wire::to_cdr(&info),
            ));
        }
        // A recorder logs in arrival order.
        messages.sort_by_key(|m| m.0);
        for (t, topic, bytes) in messages {
            bag.write_raw(topic, t as u64, &bytes)?;
        }
    }
    bag.finish()
}

fn camera_info(k: &Intrinsics, cam_ns: i64) -> CameraInfo<Header2> {
    CameraInfo {
        header: header(cam_ns, "camera"),
        height: k.height,
        width: k.width,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [
            k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
        binning_x: 0,
        binning_y: 0,
        roi: RegionOfInterest::default(),
    }
}
