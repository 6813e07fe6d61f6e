//! `--dataset rosbag` on bags written by another tool (rosbags, Python: its own CDR and
//! ROS 1 serialisers and message definitions; scripts/fixtures/write_bags.py): an
//! Ouster-style organised cloud with NaN and zero points in a rosbag2 MCAP folder, PNG
//! compressed images at another rate than the LiDAR, NavSatFix and /tf; a ROS 1 bag in
//! LZ4 chunks with float64 coordinates, padded bgr8 rows and odometry. What the frames
//! must hold was computed by that script (crates/rosbag/tests/data/expected.json).

use liploc_core::frames::{Frame, FramesReader};
use liploc_lidar::project;
use liploc_preprocess::rosbag::{run_bag, BagOptions, LidarModel};
use liploc_preprocess::{PreprocessParams, Selection};
use serde_json::Value;
use std::path::{Path, PathBuf};

fn data() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../rosbag/tests/data")
}

fn expected() -> Value {
    serde_json::from_str(&std::fs::read_to_string(data().join("expected.json")).unwrap()).unwrap()
}

fn options(bag: &Path, pose_topic: &str) -> BagOptions {
    BagOptions {
        bag: bag.to_path_buf(),
        lidar_topic: None,
        camera_topic: None,
        pose_topic: Some(pose_topic.into()),
        map_frame: None,
        max_dt_ns: 50_000_000,
    }
}

/// The camera at its own size, so the frame holds the decoded pixels unchanged.
fn params(size: (u32, u32)) -> PreprocessParams {
    PreprocessParams {
        camera_width: size.0,
        camera_height: size.1,
        projection: LidarModel::Os1_64.projection(),
        ..PreprocessParams::default()
    }
}

fn read(path: &Path) -> Vec<Frame> {
    let r = FramesReader::open(path).unwrap();
    let indices = r.meta().frame_indices.clone();
    indices.into_iter().map(|i| r.frame(i).unwrap()).collect()
}

/// Frames against the script's scans: points (through the same projection), pixels,
/// stamps; returns the frames for the pose checks.
fn check_frames(bag: &Path, pose_topic: &str, want: &Value, out: &Path) -> Vec<(Frame, Value)> {
    let scans = want["scans"].as_array().unwrap();
    let size = &scans[0]["image_size"];
    let size = (
        size[0].as_u64().unwrap() as u32,
        size[1].as_u64().unwrap() as u32,
    );
    let r = run_bag(
        &options(bag, pose_topic),
        &params(size),
        &Selection::default(),
        out,
        |_| {},
        |_| {},
    )
    .unwrap();
    assert_eq!(r.lidar_topic, want["lidar_topic"]);
    assert_eq!(r.camera_topic, want["camera_topic"]);
    let paired: Vec<(usize, &Value)> = scans
        .iter()
        .enumerate()
        .filter(|(_, s)| !s["image"].is_null())
        .collect();
    assert_eq!(r.pairing.paired, paired.len());
    assert_eq!(r.pairing.scans_without_image, scans.len() - paired.len());
    let frames = read(out);
    assert_eq!(frames.len(), paired.len());
    let p = params(size);
    let mut out = Vec::new();
    for (frame, (k, scan)) in frames.into_iter().zip(paired) {
        assert_eq!(frame.index, k as u64);
        assert_eq!(frame.timestamp_ns, scan["stamp_ns"].as_u64().unwrap());
        let points: Vec<[f32; 4]> = scan["points"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| std::array::from_fn(|i| p[i].as_f64().unwrap() as f32))
            .collect();
        assert_eq!(frame.range, project(&points, &p.projection), "scan {k}");
        assert!(
            frame.range.range_m.iter().any(|&r| r > 0.0),
            "scan {k} landed outside the crop"
        );
        let rgb: Vec<u8> = scan["image_rgb"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u8)
            .collect();
        assert_eq!(frame.camera.data, rgb, "scan {k}'s image");
        out.push((frame, scan.clone()));
    }
    out
}

fn assert_pose(frame: &Frame, want: &Value) {
    let pose = frame.pose.expect("a pose");
    let t = pose.translation();
    for i in 0..3 {
        assert!(
            (t[i] - want["position"][i].as_f64().unwrap()).abs() < 1e-6,
            "frame {}: {t:?} vs {want}",
            frame.index
        );
    }
    let q = pose.quaternion_xyzw();
    let w: Vec<f64> = (0..4)
        .map(|i| want["quaternion_xyzw"][i].as_f64().unwrap())
        .collect();
    let dot: f64 = (0..4).map(|i| q[i] * w[i]).sum();
    assert!(
        dot.abs() > 1.0 - 1e-10,
        "frame {}: {q:?} vs {w:?}",
        frame.index
    );
}

#[test]
fn rosbag2_mcap_folder_of_another_writer() {
    let want = &expected()["ouster_rosbag2"];
    let dir = tempfile::tempdir().unwrap();
    let bag = data().join("ouster_rosbag2");
    // /tf: the LiDAR (os_sensor) in map through the static mount.
    for (frame, scan) in check_frames(&bag, "/tf", want, &dir.path().join("tf.mcap")) {
        match scan["pose_tf"].is_null() {
            true => assert!(frame.pose.is_none()),
            false => assert_pose(&frame, &scan["pose_tf"]),
        }
    }
    let meta = FramesReader::open(&dir.path().join("tf.mcap"))
        .unwrap()
        .meta()
        .clone();
    assert!(
        meta.pose_frame.contains("os_sensor") && meta.pose_frame.contains("map"),
        "{}",
        meta.pose_frame
    );
    // NavSatFix: east-north-up positions.
    for (frame, scan) in check_frames(&bag, "/gps/fix", want, &dir.path().join("gnss.mcap")) {
        let t = frame.pose.unwrap().translation();
        for i in 0..3 {
            assert!(
                (t[i] - scan["position_gnss"][i].as_f64().unwrap()).abs() < 1e-6,
                "{t:?} vs {}",
                scan["position_gnss"]
            );
        }
    }
    // The camera's intrinsics came from its CameraInfo.
    let bag_info = &meta.provenance.parameters["rosbag"];
    assert_eq!(bag_info["camera_info_topic"], "/camera/camera_info");
    assert_eq!(bag_info["camera_intrinsics"]["k"][0], 10.0);
}

#[test]
fn ros1_bag_of_another_writer() {
    let want = &expected()["velodyne_ros1"];
    let dir = tempfile::tempdir().unwrap();
    let bag = data().join("velodyne_ros1.bag");
    // The only pose topic is found without being named.
    let mut o = options(&bag, "");
    o.pose_topic = None;
    let scans = want["scans"].as_array().unwrap();
    let size = (
        scans[0]["image_size"][0].as_u64().unwrap() as u32,
        scans[0]["image_size"][1].as_u64().unwrap() as u32,
    );
    let r = run_bag(
        &o,
        &params(size),
        &Selection::default(),
        &dir.path().join("a.mcap"),
        |_| {},
        |_| {},
    )
    .unwrap();
    assert_eq!(r.pose_topic.as_deref(), Some("/odom"));
    for (frame, scan) in check_frames(&bag, "/odom", want, &dir.path().join("odom.mcap")) {
        assert_pose(&frame, &scan["pose_odom"]);
    }
}
