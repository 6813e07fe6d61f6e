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
        enu_origin: None,
        crop_to_camera: false,
        rows_from_ring: false,
        lidar_to_camera: None,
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

/// A small ROS 2 bag of our own making, with knobs for what can go wrong.
struct Knobs {
    scan_stamps_ms: Vec<i64>,
    info_size: (u32, u32),
    empty_camera: bool,
    encoding: &'static str,
    /// Poses (/tf) for this many scans from the first.
    poses: usize,
    summary: bool,
}

impl Default for Knobs {
    fn default() -> Self {
        Self {
            scan_stamps_ms: vec![0, 100, 200],
            info_size: (2, 2),
            empty_camera: false,
            encoding: "cdr",
            poses: usize::MAX,
            summary: true,
        }
    }
}

fn small_bag(path: &Path, k: &Knobs) {
    use liploc_rosbag::msg::*;
    use liploc_rosbag::write::BagWriter;
    let h = |ms: i64, frame: &str| Header2 {
        stamp: Time::from_ns(1_000_000_000_000 + ms * 1_000_000),
        frame_id: frame.into(),
    };
    let mut bag = if k.summary {
        BagWriter::create(path).unwrap()
    } else {
        BagWriter::create_without_summary(path).unwrap()
    };
    bag.topic("/points", "sensor_msgs/msg/PointCloud2").unwrap();
    bag.topic("/image", "sensor_msgs/msg/Image").unwrap();
    bag.topic("/camera_info", "sensor_msgs/msg/CameraInfo")
        .unwrap();
    bag.topic("/tf", "tf2_msgs/msg/TFMessage").unwrap();
    let field = |name: &str, offset| PointField {
        name: name.into(),
        offset,
        datatype: 7,
        count: 1,
    };
    for (i, &ms) in k.scan_stamps_ms.iter().enumerate() {
        let mut data = Vec::new();
        for v in [5.0f32, 0.5, 0.1] {
            data.extend(v.to_le_bytes());
        }
        let cloud = PointCloud2 {
            header: h(ms, "lidar"),
            height: 1,
            width: 1,
            fields: vec![field("x", 0), field("y", 4), field("z", 8)],
            is_bigendian: false,
            point_step: 12,
            row_step: 12,
            data,
            is_dense: true,
        };
        let t = (1_000_000_000_000 + i as i64 * 100_000_000) as u64;
        bag.write("/points", t, &cloud).unwrap();
        if !k.empty_camera {
            let image = Image {
                header: h(ms + 5, "camera"),
                height: 2,
                width: 2,
                encoding: "rgb8".into(),
                is_bigendian: 0,
                step: 6,
                data: vec![9; 12],
            };
            bag.write("/image", t + 1, &image).unwrap();
        }
        let info = CameraInfo {
            header: h(ms + 5, "camera"),
            height: k.info_size.1,
            width: k.info_size.0,
            distortion_model: String::new(),
            d: vec![],
            k: [0.0; 9],
            r: [0.0; 9],
            p: [0.0; 12],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest::default(),
        };
        bag.write("/camera_info", t + 1, &info).unwrap();
        let tf = TfMessage {
            transforms: vec![TransformStamped {
                header: h(ms, "odom"),
                child_frame_id: "lidar".into(),
                transform: Pose::default(),
            }],
        };
        if i < k.poses {
            bag.write("/tf", t, &tf).unwrap();
        }
    }
    bag.finish().unwrap();
    if k.encoding != "cdr" {
        // The same file with another message encoding named on its channels.
        let mut bytes = std::fs::read(path).unwrap();
        let from = b"\x03\x00\x00\x00cdr";
        let to = b"\x03\x00\x00\x00xdr";
        let mut i = 0;
        while i + from.len() <= bytes.len() {
            if &bytes[i..i + from.len()] == from {
                bytes[i..i + from.len()].copy_from_slice(to);
            }
            i += 1;
        }
        std::fs::write(path, bytes).unwrap();
    }
}

fn error_of(bag: &Path, o: impl FnOnce(&mut BagOptions), out: &Path) -> liploc_core::Error {
    let mut opts = options(bag, "/tf");
    o(&mut opts);
    let e = run_bag(
        &opts,
        &params((2, 2)),
        &Selection::default(),
        out,
        |_| {},
        |_| {},
    )
    .err()
    .expect("refused");
    assert!(!out.exists(), "no output after: {e}");
    e
}

#[test]
fn bad_bags_name_the_file_topic_and_time_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("frames.mcap");
    let good = dir.path().join("good.mcap");
    small_bag(&good, &Knobs::default());
    let r = run_bag(
        &options(&good, "/tf"),
        &params((2, 2)),
        &Selection::default(),
        &out,
        |_| {},
        |_| {},
    )
    .unwrap();
    assert_eq!(r.pairing.paired, 3);
    std::fs::remove_file(&out).unwrap();
    let msg = |e: liploc_core::Error| e.to_string();

    // Without a summary section: read by scanning, the same frames.
    let streamed = dir.path().join("streamed.mcap");
    small_bag(
        &streamed,
        &Knobs {
            summary: false,
            ..Knobs::default()
        },
    );
    assert!(std::fs::metadata(&streamed).unwrap().len() < std::fs::metadata(&good).unwrap().len());
    let r = run_bag(
        &options(&streamed, "/tf"),
        &params((2, 2)),
        &Selection::default(),
        &out,
        |_| {},
        |_| {},
    )
    .unwrap();
    assert_eq!(
        (r.pairing.paired, r.outcome.meta.frames_without_pose),
        (3, 0)
    );
    std::fs::remove_file(&out).unwrap();
    // Poses that stop before the last scan: it is kept without a pose, and counted.
    let short = dir.path().join("short.mcap");
    small_bag(
        &short,
        &Knobs {
            poses: 2,
            ..Knobs::default()
        },
    );
    let r = run_bag(
        &options(&short, "/tf"),
        &params((2, 2)),
        &Selection::default(),
        &out,
        |_| {},
        |_| {},
    )
    .unwrap();
    assert_eq!((r.pairing.paired, r.pairing.frames_without_pose), (3, 1));
    assert_eq!(read(&out)[2].pose, None);
    std::fs::remove_file(&out).unwrap();

    // --crop camera without the transform on /tf_static: asked for, then given by flag.
    let e = error_of(&good, |o| o.crop_to_camera = true, &out);
    assert!(
        matches!(e, liploc_core::Error::Usage(_)) && e.to_string().contains("--lidar-to-camera"),
        "{e}"
    );
    let mut o = options(&good, "/tf");
    o.crop_to_camera = true;
    // The camera looking along the LiDAR's x axis (z forward, x right, y down).
    o.lidar_to_camera = Some([0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5]);
    let e = run_bag(
        &o,
        &params((2, 2)),
        &Selection::default(),
        &out,
        |_| {},
        |_| {},
    )
    .err()
    .unwrap()
    .to_string();
    // The small bag's CameraInfo has no focal length: refused with the reason.
    assert!(e.contains("focal length"), "{e}");

    // Truncated: the recorder died mid-write.
    let bytes = std::fs::read(&good).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let e = msg(error_of(&cut, |_| {}, &out));
    assert!(e.contains("cut.mcap") && e.contains("truncated"), "{e}");
    let ros1 = dir.path().join("cut.bag");
    let b1 = std::fs::read(data().join("velodyne_ros1.bag")).unwrap();
    std::fs::write(&ros1, &b1[..b1.len() / 2]).unwrap();
    let e = msg(error_of(
        &ros1,
        |o| o.pose_topic = Some("/odom".into()),
        &out,
    ));
    assert!(e.contains("cut.bag") && e.contains("reindex"), "{e}");

    // A topic that is not there: a usage error listing what there is, with types and counts.
    let e = error_of(&good, |o| o.lidar_topic = Some("/velodyne".into()), &out);
    assert!(matches!(e, liploc_core::Error::Usage(_)));
    let e = msg(e);
    assert!(
        e.contains("/velodyne") && e.contains("/points (sensor_msgs/PointCloud2, 3 messages)"),
        "{e}"
    );
    // The wrong type on a named topic.
    let e = msg(error_of(
        &good,
        |o| o.camera_topic = Some("/points".into()),
        &out,
    ));
    assert!(e.contains("/points is a sensor_msgs/PointCloud2"), "{e}");

    // A named topic with no messages.
    let empty = dir.path().join("empty.mcap");
    small_bag(
        &empty,
        &Knobs {
            empty_camera: true,
            ..Knobs::default()
        },
    );
    let e = msg(error_of(
        &empty,
        |o| o.camera_topic = Some("/image".into()),
        &out,
    ));
    assert!(
        e.contains("empty.mcap") && e.contains("/image") && e.contains("no messages"),
        "{e}"
    );

    // No path in the tf tree between the two frames.
    let e = msg(error_of(&good, |o| o.map_frame = Some("map".into()), &out));
    assert!(
        e.contains("lidar") && e.contains("map") && e.contains("frames: lidar, odom"),
        "{e}"
    );

    // A clock that jumps backwards.
    let back = dir.path().join("back.mcap");
    small_bag(
        &back,
        &Knobs {
            scan_stamps_ms: vec![0, 100, 50],
            ..Knobs::default()
        },
    );
    let e = msg(error_of(&back, |_| {}, &out));
    assert!(
        e.contains("back.mcap")
            && e.contains("/points")
            && e.contains("1000.050000000 s")
            && e.contains("backwards"),
        "{e}"
    );

    // An image whose size is not its CameraInfo's.
    let info = dir.path().join("info.mcap");
    small_bag(
        &info,
        &Knobs {
            info_size: (640, 480),
            ..Knobs::default()
        },
    );
    let e = msg(error_of(&info, |_| {}, &out));
    assert!(
        e.contains("2x2") && e.contains("640x480") && e.contains("/image"),
        "{e}"
    );

    // An encoding liploc does not decode.
    let xdr = dir.path().join("xdr.mcap");
    small_bag(
        &xdr,
        &Knobs {
            encoding: "xdr",
            ..Knobs::default()
        },
    );
    let e = msg(error_of(&xdr, |_| {}, &out));
    assert!(e.contains("xdr.mcap") && e.contains("\"xdr\""), "{e}");

    // Not a bag at all.
    let text = dir.path().join("notes.mcap");
    std::fs::write(&text, "hello").unwrap();
    let e = msg(error_of(&text, |_| {}, &out));
    assert!(e.contains("notes.mcap") && e.contains("not an MCAP"), "{e}");
}

/// Real KITTI raw frames (the fixture's three scans of drive 0001, frame 5 without an
/// OXTS pose) recorded as a bag the way kitti2bag-style converters write them (x, y, z,
/// intensity float32; rgb8 images; odometry): the same frames as the KITTI raw path.
#[test]
fn real_kitti_scans_through_a_bag_give_the_kitti_path_frames() {
    use liploc_datasets::{open_sequence, read_image, read_scan, DatasetKind};
    use liploc_rosbag::msg::*;
    use liploc_rosbag::write::BagWriter;
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/kitti-raw-mini");
    let seq = open_sequence(DatasetKind::KittiRaw, &root, "2011_09_26_drive_0001").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let kitti_out = dir.path().join("kitti.mcap");
    let params = PreprocessParams::default();
    liploc_preprocess::run(&seq, &params, &Selection::default(), &kitti_out, |_| {}).unwrap();
    let want = read(&kitti_out);
    assert_eq!(want.len(), 3);

    let bag = dir.path().join("kitti_raw.mcap");
    let mut w = BagWriter::create(&bag).unwrap();
    w.topic("/kitti/velo/pointcloud", "sensor_msgs/msg/PointCloud2")
        .unwrap();
    w.topic(
        "/kitti/camera_color_left/image_raw",
        "sensor_msgs/msg/Image",
    )
    .unwrap();
    w.topic("/kitti/oxts/odom", "nav_msgs/msg/Odometry")
        .unwrap();
    let header = |ns: u64, frame: &str| Header2 {
        stamp: Time::from_ns(ns as i64),
        frame_id: frame.into(),
    };
    let f = |name: &str, offset| PointField {
        name: name.into(),
        offset,
        datatype: 7,
        count: 1,
    };
    for src in &seq.frames {
        let t = src.timestamp_ns;
        if let Some(p) = src.pose {
            let [x, y, z] = p.translation();
            let [qx, qy, qz, qw] = p.quaternion_xyzw();
            let odom = Odometry {
                header: header(t, "world"),
                child_frame_id: "imu_link".into(),
                pose: PoseWithCovariance {
                    pose: Pose {
                        position: Vector3 { x, y, z },
                        orientation: Quaternion {
                            x: qx,
                            y: qy,
                            z: qz,
                            w: qw,
                        },
                    },
                    covariance: [[0.0; 6]; 6],
                },
                twist: TwistWithCovariance::default(),
            };
            w.write("/kitti/oxts/odom", t, &odom).unwrap();
        }
        let scan = read_scan(&src.scan_path).unwrap();
        let data: Vec<u8> = scan
            .points
            .iter()
            .flatten()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let cloud = PointCloud2 {
            header: header(t, "velo_link"),
            height: 1,
            width: scan.points.len() as u32,
            fields: vec![f("x", 0), f("y", 4), f("z", 8), f("intensity", 12)],
            is_bigendian: false,
            point_step: 16,
            row_step: 16 * scan.points.len() as u32,
            data,
            is_dense: true,
        };
        w.write("/kitti/velo/pointcloud", t, &cloud).unwrap();
        let img = read_image(&src.image_path).unwrap();
        let image = Image {
            header: header(t + 3_000_000, "camera_color_left"),
            height: img.height,
            width: img.width,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: img.width * 3,
            data: img.data,
        };
        w.write("/kitti/camera_color_left/image_raw", t + 3_000_000, &image)
            .unwrap();
    }
    w.finish().unwrap();
    let got = {
        let out = dir.path().join("bag.mcap");
        let r = run_bag(
            &options(&bag, "/kitti/oxts/odom"),
            &params,
            &Selection::default(),
            &out,
            |_| {},
            |_| {},
        )
        .unwrap();
        assert_eq!(r.pairing.paired, 3);
        read(&out)
    };
    for (g, k) in got.iter().zip(&want) {
        assert_eq!(g.timestamp_ns, k.timestamp_ns);
        assert_eq!(g.range, k.range, "frame {}", k.index);
        assert_eq!(g.camera, k.camera, "frame {}", k.index);
        match (g.pose, k.pose) {
            (Some(a), Some(b)) => {
                let d = (a.matrix4() - b.matrix4()).abs().max();
                assert!(d < 1e-9, "frame {}: {d}", k.index);
            }
            (None, None) => {}
            other => panic!("frame {}: {other:?}", k.index),
        }
    }
    assert!(
        got.last().unwrap().pose.is_none(),
        "frame 5 has no OXTS record"
    );
}
