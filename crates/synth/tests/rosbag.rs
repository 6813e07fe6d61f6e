//! The same synthetic drive written in the KITTI layout and as a ROS 2 bag gives the same
//! frames through liploc-preprocess: range images pixel for pixel (HDL-64E preset),
//! camera images byte for byte (raw and PNG images) or within JPEG's error, poses within
//! 1 mm after interpolation, timestamps equal.

use liploc_core::frames::{Frame, FramesReader};
use liploc_datasets::{open_sequence, DatasetKind};
use liploc_preprocess::rosbag::{run_bag, BagOptions, LidarModel};
use liploc_preprocess::{PreprocessParams, Selection};
use liploc_synth::layout::Layout;
use liploc_synth::rosbag::{BagCamera, EPOCH_S, VELODYNE_HEIGHT_M};
use liploc_synth::town::Town;
use liploc_synth::{generate, sequence_rigs, SynthConfig};
use nalgebra::{Matrix4, Vector4};
use std::path::{Path, PathBuf};

fn config(out: PathBuf, layout: Layout, camera: BagCamera) -> SynthConfig {
    SynthConfig {
        layout,
        frames: 8,
        bag_camera: camera,
        ..SynthConfig::small(out)
    }
}

fn frames(path: &Path) -> Vec<Frame> {
    let r = FramesReader::open(path).unwrap();
    r.meta()
        .frame_indices
        .clone()
        .into_iter()
        .map(|i| r.frame(i).unwrap())
        .collect()
}

fn params() -> PreprocessParams {
    PreprocessParams {
        camera_width: 160,
        camera_height: 64,
        projection: LidarModel::Hdl64e.projection(),
        ..PreprocessParams::default()
    }
}

fn bag_frames(bag: &Path, pose_topic: &str, map_frame: Option<&str>, out: &Path) -> Vec<Frame> {
    let options = BagOptions {
        bag: bag.to_path_buf(),
        lidar_topic: None,
        camera_topic: None,
        pose_topic: Some(pose_topic.into()),
        map_frame: map_frame.map(String::from),
        max_dt_ns: 50_000_000,
        enu_origin: None,
    };
    let r = run_bag(
        &options,
        &params(),
        &Selection::default(),
        out,
        |_| {},
        |_| {},
    )
    .unwrap();
    assert_eq!(r.pairing.paired, 8);
    assert!(
        (r.pairing.max_abs_offset_ms - 7.0).abs() < 1e-6,
        "{:?}",
        r.pairing
    );
    frames(out)
}

/// The synthetic camera-0 pose's rigid transform `Tr` (velodyne -> camera 0), read back
/// from the KITTI calibration the same drive wrote.
fn tr(root: &Path) -> Matrix4<f64> {
    let calib = std::fs::read_to_string(root.join("sequences/00/calib.txt")).unwrap();
    let line = calib.lines().find(|l| l.starts_with("Tr:")).unwrap();
    let v: Vec<f64> = line[3..]
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect();
    let mut m = Matrix4::identity();
    for r in 0..3 {
        for c in 0..4 {
            m[(r, c)] = v[r * 4 + c];
        }
    }
    m
}

#[test]
fn a_bag_of_the_drive_preprocesses_to_the_kitti_layouts_frames() {
    let dir = tempfile::tempdir().unwrap();
    let kitti_root = dir.path().join("kitti");
    generate(
        &config(kitti_root.clone(), Layout::Kitti, BagCamera::Raw),
        &|| {},
    )
    .unwrap();
    let seq = open_sequence(DatasetKind::Kitti, &kitti_root, "00").unwrap();
    let kitti_out = dir.path().join("kitti.mcap");
    liploc_preprocess::run(&seq, &params(), &Selection::default(), &kitti_out, |_| {}).unwrap();
    let want = frames(&kitti_out);
    assert_eq!(want.len(), 8);
    let tr = tr(&kitti_root);
    let tr_inv = tr.try_inverse().unwrap();

    for camera in [BagCamera::Raw, BagCamera::Png, BagCamera::Jpeg] {
        let root = dir.path().join(format!("bag-{camera:?}"));
        generate(&config(root.clone(), Layout::Rosbag, camera), &|| {}).unwrap();
        let bag = root.join("00.mcap");
        let tf = bag_frames(&bag, "/tf", Some("odom"), &dir.path().join("tf.mcap"));
        let odom = bag_frames(&bag, "/odom", None, &dir.path().join("odom.mcap"));
        // The tree's root is the town's map frame: the poses the renderer drove.
        let town = bag_frames(&bag, "/tf", None, &dir.path().join("town.mcap"));
        let c = config(root.clone(), Layout::Rosbag, camera);
        let rigs = sequence_rigs(&c, &Town::generate(c.town), 0);
        for (f, rig) in town.iter().zip(&rigs) {
            let d = (f.pose.unwrap().matrix4() - rig.world_from_velo)
                .abs()
                .max();
            assert!(
                d < 1e-6,
                "frame {}: {d}\n{}\n{}",
                f.index,
                f.pose.unwrap().matrix4(),
                rig.world_from_velo
            );
        }
        assert_eq!(tf.len(), want.len());
        for ((k, b), o) in want.iter().zip(&tf).zip(&odom) {
            assert_eq!(b.index, k.index);
            assert_eq!(
                b.timestamp_ns - EPOCH_S as u64 * 1_000_000_000,
                k.timestamp_ns
            );
            // Same scan, same projection: the range image bit for bit.
            assert_eq!(b.range, k.range, "frame {}", k.index);
            match camera {
                BagCamera::Raw | BagCamera::Png => {
                    assert_eq!(b.camera, k.camera, "{camera:?} frame {}", k.index)
                }
                BagCamera::Jpeg => {
                    let diff: f64 = b
                        .camera
                        .data
                        .iter()
                        .zip(&k.camera.data)
                        .map(|(x, y)| (*x as f64 - *y as f64).abs())
                        .sum::<f64>()
                        / k.camera.data.len() as f64;
                    assert!(
                        diff < 4.0 && diff > 0.0,
                        "JPEG frame {}: mean |diff| {diff}",
                        k.index
                    );
                }
            }
            // KITTI's pose is camera 0 in the first camera-0 frame; the bag's is the
            // LiDAR in odom, the base at the first frame (the first LiDAR pose lowered
            // by the mounting height): B Tr^-1 P Tr.
            let p = k.pose.unwrap().matrix4();
            let mut lift = Matrix4::identity();
            lift[(2, 3)] = VELODYNE_HEIGHT_M;
            let velo = lift * tr_inv * p * tr;
            let got = b.pose.unwrap().matrix4();
            assert!(
                (got - velo).abs().max() < 1e-3,
                "frame {}: {got} vs {velo}",
                k.index
            );
            // /odom is base_link's pose, the LiDAR 1.73 m above it.
            let base = o.pose.unwrap().matrix4();
            let lidar_origin = velo * Vector4::new(0.0, 0.0, 0.0, 1.0);
            let base_origin = velo * Vector4::new(0.0, 0.0, -VELODYNE_HEIGHT_M, 1.0);
            assert!(
                (base.column(3) - base_origin).norm() < 1e-3,
                "frame {}",
                k.index
            );
            assert!((base.column(3) - lidar_origin).norm() > 1.7);
        }
        let meta = FramesReader::open(&dir.path().join("tf.mcap"))
            .unwrap()
            .meta()
            .clone();
        assert_eq!(meta.dataset, "rosbag");
        assert_eq!(meta.ground_axes, [0, 1]);
        let bag_info = &meta.provenance.parameters["rosbag"];
        assert_eq!(bag_info["lidar_topic"], "/velodyne_points");
        assert_eq!(bag_info["pose_topic"], "/tf");
        assert_eq!(bag_info["pairing"]["paired"], 8);
        // The extrinsic from /tf_static: the camera in the LiDAR frame is Tr^-1.
        let ext: Vec<f64> = serde_json::from_value(bag_info["lidar_to_camera"].clone()).unwrap();
        for r in 0..3 {
            for c in 0..4 {
                assert!((ext[r * 4 + c] - tr_inv[(r, c)]).abs() < 1e-9);
            }
        }
    }
}
