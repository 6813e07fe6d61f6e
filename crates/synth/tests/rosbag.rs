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
        crop_to_camera: false,
        rows_from_ring: false,
        lidar_to_camera: None,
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
        // Cropped to the camera's view (its CameraInfo, /tf_static): KITTI's camera looks
        // along the LiDAR's x axis, 81.6 deg wide: columns about 450 -+ 102.
        let o = BagOptions {
            bag: bag.clone(),
            lidar_topic: None,
            camera_topic: None,
            pose_topic: Some("/odom".into()),
            map_frame: None,
            max_dt_ns: 50_000_000,
            enu_origin: None,
            crop_to_camera: true,
            rows_from_ring: false,
            lidar_to_camera: None,
        };
        // Two pose streams and no choice: refused, listing them; /tf_static is none.
        let unnamed = BagOptions {
            pose_topic: None,
            crop_to_camera: false,
            ..o.clone()
        };
        let e = run_bag(
            &unnamed,
            &params(),
            &Selection::default(),
            &dir.path().join("x.mcap"),
            |_| {},
            |_| {},
        )
        .err()
        .unwrap()
        .to_string();
        assert!(
            e.contains("/odom (nav_msgs/Odometry, 36 messages)")
                && e.contains("/tf (tf2_msgs/TFMessage"),
            "{e}"
        );
        assert!(!e.contains("/tf_static"), "{e}");
        let cropped = dir.path().join("cropped.mcap");
        let r = run_bag(
            &o,
            &params(),
            &Selection::default(),
            &cropped,
            |_| {},
            |_| {},
        )
        .unwrap();
        let crop = &r.outcome.meta.preprocessing["projection"]["crop"];
        let (c0, c1) = (
            crop["col_start"].as_u64().unwrap(),
            crop["col_end"].as_u64().unwrap(),
        );
        assert!(
            (345..=351).contains(&c0) && (549..=555).contains(&c1),
            "{crop}"
        );
        assert_eq!(frames(&cropped)[0].range.width as u64, c1 - c0);
        std::fs::remove_file(&cropped).unwrap();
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

/// A ROS 1 bag (format 2.0) of the records the format defines, written here: the bag
/// header, one uncompressed chunk of connection and message records, its index data,
/// then the connections and the chunk info. md5sums are zeros: liploc reads the type
/// names, ROS 1 tools would refuse them.
mod ros1 {
    use std::collections::BTreeMap;

    fn field(name: &str, value: &[u8]) -> Vec<u8> {
        let mut f = ((name.len() + 1 + value.len()) as u32)
            .to_le_bytes()
            .to_vec();
        f.extend(name.as_bytes());
        f.push(b'=');
        f.extend(value);
        f
    }

    fn record(fields: &[Vec<u8>], data: &[u8]) -> Vec<u8> {
        let header: Vec<u8> = fields.concat();
        let mut r = (header.len() as u32).to_le_bytes().to_vec();
        r.extend(header);
        r.extend((data.len() as u32).to_le_bytes());
        r.extend(data);
        r
    }

    fn time(ns: u64) -> [u8; 8] {
        let mut t = [0u8; 8];
        t[..4].copy_from_slice(&((ns / 1_000_000_000) as u32).to_le_bytes());
        t[4..].copy_from_slice(&((ns % 1_000_000_000) as u32).to_le_bytes());
        t
    }

    #[derive(Default)]
    pub struct Writer {
        topics: Vec<(String, String)>,
        chunk: Vec<u8>,
        /// Per connection: (time, offset in the chunk) of each message.
        index: BTreeMap<u32, Vec<(u64, u32)>>,
    }

    impl Writer {
        fn connection(&self, id: u32) -> Vec<u8> {
            let (topic, ty) = &self.topics[id as usize];
            let data = [
                field("topic", topic.as_bytes()),
                field("type", ty.as_bytes()),
                field("md5sum", &[b'0'; 32]),
                field("message_definition", b""),
            ]
            .concat();
            record(
                &[
                    field("op", &[0x07]),
                    field("topic", topic.as_bytes()),
                    field("conn", &id.to_le_bytes()),
                ],
                &data,
            )
        }

        pub fn write(&mut self, topic: &str, ty: &str, log_time_ns: u64, data: &[u8]) {
            let id = match self.topics.iter().position(|(t, _)| t == topic) {
                Some(i) => i as u32,
                None => {
                    self.topics.push((topic.into(), ty.into()));
                    let id = self.topics.len() as u32 - 1;
                    let c = self.connection(id);
                    self.chunk.extend(c);
                    id
                }
            };
            let offset = self.chunk.len() as u32;
            self.index
                .entry(id)
                .or_default()
                .push((log_time_ns, offset));
            let r = record(
                &[
                    field("op", &[0x02]),
                    field("conn", &id.to_le_bytes()),
                    field("time", &time(log_time_ns)),
                ],
                data,
            );
            self.chunk.extend(r);
        }

        pub fn finish(self) -> Vec<u8> {
            let header = |index_pos: u64| {
                let mut r = record(
                    &[
                        field("op", &[0x03]),
                        field("index_pos", &index_pos.to_le_bytes()),
                        field("conn_count", &(self.topics.len() as u32).to_le_bytes()),
                        field("chunk_count", &1u32.to_le_bytes()),
                    ],
                    &[],
                );
                // Padded to 4096 bytes, as rosbag writes it (room to rewrite it in place).
                let pad = 4096 - r.len();
                r.truncate(r.len() - 4);
                r.extend((pad as u32).to_le_bytes());
                r.extend(vec![b' '; pad]);
                r
            };
            let mut out = b"#ROSBAG V2.0\n".to_vec();
            out.extend(header(0));
            let chunk_pos = out.len() as u64;
            out.extend(record(
                &[
                    field("op", &[0x05]),
                    field("compression", b"none"),
                    field("size", &(self.chunk.len() as u32).to_le_bytes()),
                ],
                &self.chunk,
            ));
            let (mut start, mut end) = (u64::MAX, 0);
            for (id, entries) in &self.index {
                let mut data = Vec::new();
                for &(t, offset) in entries {
                    data.extend(time(t));
                    data.extend(offset.to_le_bytes());
                    (start, end) = (start.min(t), end.max(t));
                }
                out.extend(record(
                    &[
                        field("op", &[0x04]),
                        field("ver", &1u32.to_le_bytes()),
                        field("conn", &id.to_le_bytes()),
                        field("count", &(entries.len() as u32).to_le_bytes()),
                    ],
                    &data,
                ));
            }
            let index_pos = out.len() as u64;
            for id in 0..self.topics.len() as u32 {
                out.extend(self.connection(id));
            }
            let mut counts = Vec::new();
            for (id, entries) in &self.index {
                counts.extend(id.to_le_bytes());
                counts.extend((entries.len() as u32).to_le_bytes());
            }
            out.extend(record(
                &[
                    field("op", &[0x06]),
                    field("ver", &1u32.to_le_bytes()),
                    field("chunk_pos", &chunk_pos.to_le_bytes()),
                    field("start_time", &time(start)),
                    field("end_time", &time(end)),
                    field("count", &(self.index.len() as u32).to_le_bytes()),
                ],
                &counts,
            ));
            let h = header(index_pos);
            out[13..13 + h.len()].copy_from_slice(&h);
            out
        }
    }
}

/// The synthetic drive's ROS 2 bag rewritten as a ROS 1 bag: every message decoded from
/// CDR and serialised as ROS 1 does, with ROS 1's header (`seq`, `time`).
fn ros2_to_ros1(bag: &Path, out: &Path) {
    use liploc_rosbag::msg::*;
    use liploc_rosbag::wire::{decode, to_ros1, Encoding};
    fn h1(h: Header2) -> Header1 {
        Header1 {
            seq: 0,
            secs: h.stamp.sec as u32,
            nsecs: h.stamp.nanosec,
            frame_id: h.frame_id,
        }
    }
    let rec = liploc_rosbag::Recording::open(bag).unwrap();
    let names: Vec<&str> = rec.topics.keys().map(String::as_str).collect();
    let mut w = ros1::Writer::default();
    rec.for_each(&names, |m| {
        let e = Encoding::Cdr;
        let bytes = match m.msg_type {
            "sensor_msgs/PointCloud2" => {
                let c: PointCloud2<Header2> = decode(e, m.data).unwrap();
                to_ros1(&PointCloud2 {
                    header: h1(c.header),
                    height: c.height,
                    width: c.width,
                    fields: c.fields,
                    is_bigendian: c.is_bigendian,
                    point_step: c.point_step,
                    row_step: c.row_step,
                    data: c.data,
                    is_dense: c.is_dense,
                })
            }
            "sensor_msgs/Image" => {
                let i: Image<Header2> = decode(e, m.data).unwrap();
                to_ros1(&Image {
                    header: h1(i.header),
                    height: i.height,
                    width: i.width,
                    encoding: i.encoding,
                    is_bigendian: i.is_bigendian,
                    step: i.step,
                    data: i.data,
                })
            }
            "sensor_msgs/CameraInfo" => {
                let c: CameraInfo<Header2> = decode(e, m.data).unwrap();
                to_ros1(&CameraInfo {
                    header: h1(c.header),
                    height: c.height,
                    width: c.width,
                    distortion_model: c.distortion_model,
                    d: c.d,
                    k: c.k,
                    r: c.r,
                    p: c.p,
                    binning_x: c.binning_x,
                    binning_y: c.binning_y,
                    roi: c.roi,
                })
            }
            "nav_msgs/Odometry" => {
                let o: Odometry<Header2> = decode(e, m.data).unwrap();
                to_ros1(&Odometry {
                    header: h1(o.header),
                    child_frame_id: o.child_frame_id,
                    pose: o.pose,
                    twist: o.twist,
                })
            }
            "tf2_msgs/TFMessage" => {
                let t: TfMessage<Header2> = decode(e, m.data).unwrap();
                to_ros1(&TfMessage {
                    transforms: t
                        .transforms
                        .into_iter()
                        .map(|t| TransformStamped {
                            header: h1(t.header),
                            child_frame_id: t.child_frame_id,
                            transform: t.transform,
                        })
                        .collect(),
                })
            }
            other => panic!("{other}"),
        };
        w.write(m.topic, m.msg_type, m.log_time_ns, &bytes);
        Ok(())
    })
    .unwrap();
    std::fs::write(out, w.finish()).unwrap();
}

#[test]
fn a_ros1_bag_of_the_drive_gives_the_same_frames() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("bag");
    generate(
        &config(root.clone(), Layout::Rosbag, BagCamera::Raw),
        &|| {},
    )
    .unwrap();
    let bag1 = dir.path().join("drive.bag");
    ros2_to_ros1(&root.join("00.mcap"), &bag1);
    let rec = liploc_rosbag::Recording::open(&bag1).unwrap();
    assert_eq!(rec.storage, liploc_rosbag::Storage::Ros1Bag);
    assert_eq!(rec.topics["/velodyne_points"].count, 8);
    // The camera at twice the LiDAR's rate: every scan still takes its own image.
    assert_eq!(rec.topics["/camera/image_raw"].count, 15);
    for (topic, map) in [("/tf", Some("map")), ("/odom", None)] {
        let want = bag_frames(
            &root.join("00.mcap"),
            topic,
            map,
            &dir.path().join("ros2.mcap"),
        );
        let got = bag_frames(&bag1, topic, map, &dir.path().join("ros1.mcap"));
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert_eq!((g.index, g.timestamp_ns), (w.index, w.timestamp_ns));
            assert_eq!(g.range, w.range);
            assert_eq!(g.camera, w.camera);
            assert_eq!(g.pose, w.pose, "{topic} frame {}", g.index);
        }
    }
}
