//! A robot's recording -> one frames MCAP: each LiDAR scan of a ROS bag paired with the
//! camera image nearest in time, its pose interpolated at the scan's stamp, and made into
//! the same range image and camera image as a dataset's frame.
//!
//! The bag is read twice, streaming: first the stamps of every scan and image and the
//! (small) pose messages, from which the pairs are chosen; then the scans and images
//! themselves, each pair processed as soon as both halves have arrived. Memory holds the
//! messages between a scan and its image, not the recording.

use crate::{resize_rgb, FrameStats, Outcome, PreprocessParams, Selection, TOOL};
use liploc_core::frames::{Frame, FramesMeta, FramesWriter};
use liploc_core::names::Named;
use liploc_core::provenance::{hash_bytes, CombinedHash, Provenance};
use liploc_core::{Error, Pose, Result};
use liploc_lidar::{project, ProjectionParams};
use liploc_rosbag::camera::{self, CameraImage, Intrinsics};
use liploc_rosbag::cloud::{decode_cloud, Cloud};
use liploc_rosbag::poses::{self, seconds, to_pose, Enu, PoseMessage, TfTree, Track};
use liploc_rosbag::wire::header_of;
use liploc_rosbag::{Recording, Topic, POINT_CLOUD2};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Spinning LiDARs by their vertical field of view and beam count: the range image gets
/// one row per beam over the sensor's field of view (manufacturers' data sheets).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum LidarModel {
    Hdl64e,
    Vlp32c,
    Vlp16,
    Os1_64,
    Os1_128,
    PandarXt32,
}

liploc_core::named!(
    LidarModel,
    "LiDAR model",
    Hdl64e => "hdl64e": "Velodyne HDL-64E, KITTI's: 64 rows, +3 to -25 deg as the paper projects (the release's range image)",
    Vlp32c => "vlp32c": "Velodyne VLP-32C: 32 rows, +15 to -25 deg",
    Vlp16 => "vlp16": "Velodyne VLP-16 (Puck): 16 rows, +15 to -15 deg",
    Os1_64 => "os1-64": "Ouster OS1-64: 64 rows, +22.5 to -22.5 deg",
    Os1_128 => "os1-128": "Ouster OS1-128: 128 rows, +22.5 to -22.5 deg",
    PandarXt32 => "pandar-xt32": "Hesai Pandar XT32: 32 rows, +15 to -16 deg",
);

impl LidarModel {
    /// (rows, fov up, fov down) in degrees.
    pub fn geometry(self) -> (u32, f32, f32) {
        match self {
            LidarModel::Hdl64e => (64, 3.0, -25.0),
            LidarModel::Vlp32c => (32, 15.0, -25.0),
            LidarModel::Vlp16 => (16, 15.0, -15.0),
            LidarModel::Os1_64 => (64, 22.5, -22.5),
            LidarModel::Os1_128 => (128, 22.5, -22.5),
            LidarModel::PandarXt32 => (32, 15.0, -16.0),
        }
    }

    /// The projection for this sensor: the release's 900 columns, 50 m range and crop
    /// (the upper half of the rows, the middle third of the columns).
    pub fn projection(self) -> ProjectionParams {
        let (height, fov_up_deg, fov_down_deg) = self.geometry();
        let base = ProjectionParams::default();
        ProjectionParams {
            height,
            fov_up_deg,
            fov_down_deg,
            crop: Some(liploc_lidar::Crop::release(height, base.width)),
            ..base
        }
    }
}

/// Which recording, and which of its topics.
#[derive(Debug, Clone, PartialEq)]
pub struct BagOptions {
    pub bag: PathBuf,
    pub lidar_topic: Option<String>,
    pub camera_topic: Option<String>,
    /// `Some("none")` reads no poses.
    pub pose_topic: Option<String>,
    /// The fixed frame of a `/tf` pose source (default: the root of the LiDAR's tree).
    pub map_frame: Option<String>,
    /// A scan's image must lie within this many nanoseconds of it.
    pub max_dt_ns: i64,
    /// The camera's pose in the LiDAR frame, `[x, y, z, qx, qy, qz, qw]` (as
    /// `static_transform_publisher` takes it, LiDAR the parent), where /tf_static lacks it.
    pub lidar_to_camera: Option<[f64; 7]>,
    /// Rows from each point's ring field (the beam that measured it) instead of its
    /// elevation angle (the paper's projection).
    pub rows_from_ring: bool,
    /// Crop the range image to the camera's field of view, from its CameraInfo and the
    /// LiDAR -> camera transform on /tf_static, instead of the release's fixed crop.
    pub crop_to_camera: bool,
    /// NavSatFix poses: the east-north-up origin (latitude, longitude in degrees,
    /// altitude in metres); default the first fix. Drives to be compared need one origin.
    pub enu_origin: Option<[f64; 3]>,
}

/// The topic of one of `types` that `chosen` names, or the only one there is.
fn pick<'a>(
    rec: &'a Recording,
    what: &str,
    flag: &str,
    types: &[&str],
    chosen: Option<&str>,
) -> Result<&'a Topic> {
    // /tf_static holds the fixed transforms, never a pose stream of its own.
    let candidates: Vec<&Topic> = rec
        .topics_of(types)
        .into_iter()
        .filter(|t| t.name != "/tf_static")
        .collect();
    let describe = |c: &[&Topic]| {
        if c.is_empty() {
            format!(
                "the recording has none; its topics:\n{}",
                Recording::describe_topics(&rec.topics.values().collect::<Vec<_>>())
            )
        } else {
            format!("candidates:\n{}", Recording::describe_topics(c))
        }
    };
    match chosen {
        Some(name) => {
            let t = rec.topics.get(name).ok_or_else(|| {
                Error::Usage(format!(
                    "{}: no topic {name} ({flag}); {}",
                    rec.path.display(),
                    describe(&candidates)
                ))
            })?;
            if !types.contains(&t.msg_type.as_str()) {
                return Err(Error::Usage(format!(
                    "{}: {flag} {name} is a {}, not a {what} ({})",
                    rec.path.display(),
                    t.msg_type,
                    types.join(" or ")
                )));
            }
            if t.count == 0 {
                return Err(Error::invalid(
                    &rec.path,
                    format!("topic {name} ({flag}) has no messages"),
                ));
            }
            Ok(t)
        }
        None => match candidates.as_slice() {
            [one] => Ok(one),
            many => Err(Error::Usage(format!(
                "{}: {} {what} topics; name one with {flag}. {}",
                rec.path.display(),
                if many.is_empty() { "no" } else { "several" },
                describe(many)
            ))),
        },
    }
}

/// Where the poses come from.
enum PoseSource {
    None,
    Track {
        parent: String,
        child: String,
        track: Track,
    },
    Tf {
        map_frame: Option<String>,
        tree: TfTree,
    },
    Fix {
        origin: Option<Enu>,
        track: Track,
    },
}

/// Everything the first pass learns.
struct Index {
    scans: Vec<(i64, String)>,
    images: Vec<i64>,
    camera_frame: Option<String>,
    raw_size: Option<(u32, u32, i64)>,
    intrinsics: Option<(String, Intrinsics)>,
    statics: TfTree,
    has_static: bool,
    poses: PoseSource,
}

/// A message time for errors: the stamp, in seconds.
fn at(stamp_ns: i64) -> String {
    format!("stamp {} s", seconds(stamp_ns))
}

fn decode_error(file: &Path, topic: &str, stamp: u64, e: String) -> Error {
    Error::invalid(
        file,
        format!(
            "topic {topic}, message logged at {} s: {e}",
            seconds(stamp as i64)
        ),
    )
}

/// Stamps must not go backwards within a topic.
fn check_order(file: &Path, topic: &str, last: Option<i64>, stamp: i64) -> Result<()> {
    match last {
        Some(l) if stamp < l => Err(Error::invalid(
            file,
            format!(
                "topic {topic}: {} is earlier than the message before it ({}): the clock jumps backwards",
                at(stamp),
                at(l)
            ),
        )),
        _ => Ok(()),
    }
}

/// Topics picked for a run, and their types.
struct Topics<'a> {
    lidar: &'a Topic,
    camera: &'a Topic,
    info: Option<&'a Topic>,
    pose: Option<&'a Topic>,
    tf_static: Option<&'a Topic>,
}

fn pick_topics<'a>(rec: &'a Recording, o: &BagOptions) -> Result<Topics<'a>> {
    let lidar = pick(
        rec,
        "LiDAR",
        "--lidar-topic",
        &[POINT_CLOUD2],
        o.lidar_topic.as_deref(),
    )?;
    let camera = pick(
        rec,
        "camera",
        "--camera-topic",
        &[camera::IMAGE, camera::COMPRESSED_IMAGE],
        o.camera_topic.as_deref(),
    )?;
    // The camera's CameraInfo: beside it in its namespace, else the only one.
    let infos = rec.topics_of(&[camera::CAMERA_INFO]);
    let ns = camera.name.rsplit_once('/').map_or("", |(ns, _)| ns);
    let info = infos
        .iter()
        .find(|t| t.name == format!("{ns}/camera_info"))
        .or(if infos.len() == 1 {
            infos.first()
        } else {
            None
        })
        .copied();
    let pose = match o.pose_topic.as_deref() {
        Some("none") => None,
        chosen => {
            let types: Vec<&str> = poses::POSE_TYPES.to_vec();
            // /tf_static is not a pose stream of its own.
            let candidates: Vec<&Topic> = rec
                .topics_of(&types)
                .into_iter()
                .filter(|t| t.name != "/tf_static")
                .collect();
            if chosen.is_none() && candidates.len() == 1 {
                Some(candidates[0])
            } else if chosen.is_none() && candidates.is_empty() {
                None
            } else {
                Some(
                    pick(rec, "pose", "--pose-topic", &types, chosen).map_err(|e| {
                        match (e, chosen) {
                            (Error::Usage(m), None) => Error::Usage(m.replace(
                                "name one with --pose-topic.",
                                "name one with --pose-topic (or --pose-topic none).",
                            )),
                            (e, _) => e,
                        }
                    })?,
                )
            }
        }
    };
    let tf_static = rec
        .topics
        .get("/tf_static")
        .filter(|t| t.msg_type == poses::TF_MESSAGE);
    Ok(Topics {
        lidar,
        camera,
        info,
        pose,
        tf_static,
    })
}

fn first_pass(rec: &Recording, t: &Topics<'_>, o: &BagOptions) -> Result<Index> {
    let mut index = Index {
        scans: Vec::new(),
        images: Vec::new(),
        camera_frame: None,
        raw_size: None,
        intrinsics: None,
        statics: TfTree::default(),
        has_static: false,
        poses: match t.pose.map(|p| p.msg_type.as_str()) {
            None => PoseSource::None,
            Some(poses::TF_MESSAGE) => PoseSource::Tf {
                map_frame: o.map_frame.clone(),
                tree: TfTree::default(),
            },
            Some(poses::NAV_SAT_FIX) => PoseSource::Fix {
                origin: o.enu_origin.map(|[lat, lon, alt]| {
                    Enu::at(&poses::Fix {
                        stamp_ns: 0,
                        latitude_deg: lat,
                        longitude_deg: lon,
                        altitude_m: alt,
                        has_fix: true,
                    })
                }),
                track: Track::default(),
            },
            Some(_) => PoseSource::Track {
                parent: String::new(),
                child: String::new(),
                track: Track::default(),
            },
        },
    };
    let mut names = vec![t.lidar.name.as_str(), t.camera.name.as_str()];
    names.extend(t.info.map(|t| t.name.as_str()));
    names.extend(t.pose.map(|t| t.name.as_str()));
    names.extend(t.tf_static.map(|t| t.name.as_str()));
    let (lidar, camera) = (&t.lidar.name, &t.camera.name);
    rec.for_each(&names, |m| {
        let fail = |e: String| decode_error(m.file, m.topic, m.log_time_ns, e);
        if m.topic == lidar {
            let (stamp, frame) = header_of(m.encoding, m.data).map_err(fail)?;
            check_order(m.file, m.topic, index.scans.last().map(|s| s.0), stamp)?;
            index.scans.push((stamp, frame));
        } else if m.topic == camera {
            let (stamp, frame) = header_of(m.encoding, m.data).map_err(fail)?;
            check_order(m.file, m.topic, index.images.last().copied(), stamp)?;
            index.images.push(stamp);
            index.camera_frame.get_or_insert(frame);
            if index.raw_size.is_none() && m.msg_type == camera::IMAGE {
                let img = camera::decode_camera(m.msg_type, m.encoding, m.data).map_err(fail)?;
                let (w, h) = img.raw_size().expect("raw image");
                index.raw_size = Some((w, h, stamp));
            }
        } else if Some(m.topic) == t.info.map(|t| t.name.as_str()) {
            if index.intrinsics.is_none() {
                index.intrinsics =
                    Some(camera::decode_camera_info(m.encoding, m.data).map_err(fail)?);
            }
        } else if Some(m.topic) == t.tf_static.map(|t| t.name.as_str())
            && Some(m.topic) != t.pose.map(|t| t.name.as_str())
        {
            if let PoseMessage::Poses(ts) =
                poses::decode_pose(m.msg_type, m.encoding, m.data).map_err(fail)?
            {
                for s in &ts {
                    index
                        .statics
                        .add(s, true)
                        .map_err(|e| Error::invalid(m.file, format!("topic {}: {e}", m.topic)))?;
                }
                index.has_static = true;
            }
        } else {
            let msg = poses::decode_pose(m.msg_type, m.encoding, m.data).map_err(fail)?;
            let bad = |e: String| Error::invalid(m.file, format!("topic {}: {e}", m.topic));
            let backwards = |stamp: i64, last: i64| {
                bad(format!(
                    "{} is earlier than the message before it ({}): the clock jumps backwards",
                    at(stamp),
                    at(last)
                ))
            };
            match (&mut index.poses, msg) {
                (
                    PoseSource::Track {
                        parent,
                        child,
                        track,
                    },
                    PoseMessage::Poses(ps),
                ) => {
                    for p in ps {
                        if track.is_empty() {
                            *parent = p.parent.clone();
                            *child = p.child.clone();
                        }
                        track
                            .push(p.stamp_ns, p.pose)
                            .map_err(|l| backwards(p.stamp_ns, l))?;
                    }
                }
                (PoseSource::Tf { tree, .. }, PoseMessage::Poses(ps)) => {
                    for p in ps {
                        tree.add(&p, false).map_err(bad)?;
                    }
                }
                (PoseSource::Fix { origin, track }, PoseMessage::Fix(fix)) => {
                    if fix.has_fix {
                        let enu = *origin.get_or_insert_with(|| Enu::at(&fix));
                        let p = enu.position(&fix);
                        let iso = Isometry3::from_parts(
                            Translation3::from(p),
                            UnitQuaternion::identity(),
                        );
                        track
                            .push(fix.stamp_ns, iso)
                            .map_err(|l| backwards(fix.stamp_ns, l))?;
                    }
                }
                _ => unreachable!("the pose source follows the pose topic's type"),
            }
        }
        Ok(())
    })?;
    if let PoseSource::Tf { tree, .. } = &mut index.poses {
        tree.merge_static(&index.statics);
    }
    if index.scans.is_empty() {
        return Err(Error::invalid(
            &rec.path,
            format!("no message on the LiDAR topic {lidar}"),
        ));
    }
    if index.images.is_empty() {
        return Err(Error::invalid(
            &rec.path,
            format!("no message on the camera topic {camera}"),
        ));
    }
    if let (Some((w, h, stamp)), Some((_, k))) = (index.raw_size, &index.intrinsics) {
        if (k.width, k.height) != (w, h) && k.width != 0 {
            return Err(Error::invalid(
                &rec.path,
                format!(
                    "topic {camera}: the image at {} is {w}x{h} but its CameraInfo ({}) says {}x{}",
                    at(stamp),
                    t.info.expect("intrinsics came from it").name,
                    k.width,
                    k.height
                ),
            ));
        }
    }
    Ok(index)
}

/// Each scan's image (the nearest in time within `max_dt`), by scan ordinal.
fn pair(scans: &[(i64, String)], images: &[i64], max_dt_ns: i64) -> Vec<Option<usize>> {
    scans
        .iter()
        .map(|&(t, _)| {
            let i = images.partition_point(|&s| s < t);
            let best = [i.checked_sub(1), (i < images.len()).then_some(i)]
                .into_iter()
                .flatten()
                .min_by_key(|&j| ((images[j] - t).abs(), j))?;
            ((images[best] - t).abs() <= max_dt_ns).then_some(best)
        })
        .collect()
}

impl Index {
    /// The pose of the scan at `stamp` (in frame `lidar_frame`), and what it is.
    fn pose_at(&self, stamp: i64, lidar_frame: &str) -> std::result::Result<Option<Pose>, String> {
        Ok(match &self.poses {
            PoseSource::None => None,
            PoseSource::Track { track, .. } | PoseSource::Fix { track, .. } => {
                track.at(stamp).map(|p| to_pose(&p))
            }
            PoseSource::Tf { map_frame, tree } => {
                let root = Self::tf_root(map_frame.as_deref(), tree, lidar_frame)?;
                tree.lookup(&root, lidar_frame, stamp)?.map(|p| to_pose(&p))
            }
        })
    }

    fn tf_root(
        map_frame: Option<&str>,
        tree: &TfTree,
        lidar_frame: &str,
    ) -> std::result::Result<String, String> {
        match map_frame {
            Some(m) => Ok(m.to_string()),
            None => tree.root_of(lidar_frame).ok_or_else(|| {
                format!(
                    "the tf tree has no frame {lidar_frame} (frames: {})",
                    tree.frames().join(", ")
                )
            }),
        }
    }

    fn pose_frame(&self, lidar_frame: &str) -> String {
        let rep = "x forward, y left, z up (ROS REP 103)";
        match &self.poses {
            PoseSource::None => "no poses".into(),
            PoseSource::Track { parent, child, .. } => format!(
                "{} in {parent}, {rep}",
                if child.is_empty() { "the pose message's frame" } else { child }
            ),
            PoseSource::Tf { map_frame, tree } => format!(
                "{lidar_frame} (the LiDAR) in {} through /tf, {rep}",
                Self::tf_root(map_frame.as_deref(), tree, lidar_frame).unwrap_or_default()
            ),
            PoseSource::Fix { origin, .. } => format!(
                "the GNSS antenna in east-north-up metres from latitude, longitude, altitude {} (positions only, rotation identity)",
                origin.map(|o| { let [a, b, c] = o.origin(); format!("{a:.9}, {b:.9}, {c:.3}") }).unwrap_or_default()
            ),
        }
    }
}

/// The crop of the range image that the camera sees: the image's border (K's rays from
/// its edge pixels) turned into the LiDAR frame and projected as the range image
/// projects points, the bounding box of those pixels, clamped to the image. A camera
/// whose view crosses the range image's left/right seam (behind the LiDAR's x axis) or
/// lies outside its vertical field of view is refused.
pub fn camera_crop(
    p: &ProjectionParams,
    k: &[f64; 9],
    (w, h): (u32, u32),
    lidar_from_camera: &Isometry3<f64>,
) -> std::result::Result<liploc_lidar::Crop, String> {
    let (fx, cx, fy, cy) = (k[0], k[2], k[4], k[5]);
    if !(fx > 0.0 && fy > 0.0) || w == 0 || h == 0 {
        return Err(format!(
            "the camera's intrinsics (K {k:?}, {w}x{h}) have no focal length"
        ));
    }
    let (fov_up, fov_down) = (
        f64::from(p.fov_up_deg).to_radians(),
        f64::from(p.fov_down_deg).to_radians(),
    );
    let fov = fov_up.abs() + fov_down.abs();
    let pixel = |px: f64, py: f64| {
        let ray = lidar_from_camera.rotation
            * nalgebra::Vector3::new((px - cx) / fx, (py - cy) / fy, 1.0);
        let yaw = -ray.y.atan2(ray.x);
        let pitch = (ray.z / ray.norm()).asin();
        (yaw, pitch)
    };
    let (axis_yaw, _) = pixel(cx, cy);
    let (mut u0, mut u1, mut v0, mut v1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    let steps = 64;
    for i in 0..=steps {
        let t = i as f64 / steps as f64;
        let (x, y) = (t * f64::from(w), t * f64::from(h));
        for (px, py) in [(x, 0.0), (x, f64::from(h)), (0.0, y), (f64::from(w), y)] {
            let (yaw, pitch) = pixel(px, py);
            // Yaw relative to the optical axis, so a view across the seam is seen whole.
            let rel = (yaw - axis_yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            let yaw = axis_yaw + rel;
            if yaw.abs() > std::f64::consts::PI {
                return Err(format!(
                    "the camera looks across the range image's seam (its view spans yaw {:.0} deg about the LiDAR's -x axis): the crop would not be one piece",
                    yaw.to_degrees()
                ));
            }
            let u = 0.5 * (yaw / std::f64::consts::PI + 1.0) * f64::from(p.width);
            let v = (1.0 - (pitch + fov_down.abs()) / fov) * f64::from(p.height);
            (u0, u1, v0, v1) = (u0.min(u), u1.max(u), v0.min(v), v1.max(v));
        }
    }
    let clamp = |x: f64, n: u32| x.clamp(0.0, f64::from(n)) as u32;
    let crop = liploc_lidar::Crop {
        row_start: clamp(v0.floor(), p.height),
        row_end: clamp(v1.ceil(), p.height),
        col_start: clamp(u0.floor(), p.width),
        col_end: clamp(u1.ceil(), p.width),
    };
    if crop.row_start >= crop.row_end || crop.col_start >= crop.col_end {
        return Err(format!(
            "the camera's view misses the LiDAR's field of view ({} to {} deg) entirely",
            p.fov_up_deg, p.fov_down_deg
        ));
    }
    Ok(crop)
}

/// How the pairing went, for the summary and the frames file.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PairingStats {
    pub scans: usize,
    pub images: usize,
    pub paired: usize,
    pub scans_without_image: usize,
    pub max_abs_offset_ms: f64,
    pub mean_abs_offset_ms: f64,
    pub median_abs_offset_ms: f64,
    pub frames_without_pose: usize,
}

fn stats_of(
    index: &Index,
    pairs: &[Option<usize>],
    selected: &[usize],
    poses: &[Option<Pose>],
) -> PairingStats {
    let mut offsets: Vec<f64> = selected
        .iter()
        .filter_map(|&k| pairs[k].map(|j| (index.images[j] - index.scans[k].0).abs() as f64 * 1e-6))
        .collect();
    offsets.sort_by(f64::total_cmp);
    let paired = offsets.len();
    PairingStats {
        scans: selected.len(),
        images: index.images.len(),
        paired,
        scans_without_image: selected.len() - paired,
        max_abs_offset_ms: offsets.last().copied().unwrap_or(0.0),
        mean_abs_offset_ms: offsets.iter().sum::<f64>() / paired.max(1) as f64,
        median_abs_offset_ms: offsets.get(paired / 2).copied().unwrap_or(0.0),
        frames_without_pose: poses.iter().filter(|p| p.is_none()).count(),
    }
}

/// One frame's messages, decoded, waiting for processing.
struct Job {
    index: u64,
    stamp: i64,
    cloud: Cloud,
    cloud_hash: String,
    image: std::sync::Arc<(CameraImage, String)>,
    pose: Option<Pose>,
}

/// Rows of the range image from ring numbers: row 0 is the highest beam, whichever way
/// the driver numbers them (Velodyne's ring 0 is the lowest beam, Ouster's the highest),
/// told by the mean elevation of the lowest and highest ring numbers in the scan.
pub fn rows_of_rings(
    points: &[[f32; 4]],
    rings: &[u32],
    height: u32,
) -> std::result::Result<Vec<u32>, String> {
    let Some(&max) = rings.iter().max() else {
        return Ok(Vec::new());
    };
    if max >= height {
        return Err(format!(
            "ring {max} does not fit the range image's {height} rows (--lidar-model): the sensor has more beams"
        ));
    }
    let min = *rings.iter().min().expect("non-empty");
    let mean_elevation = |ring: u32| {
        let (sum, n) = points.iter().zip(rings).filter(|(_, &r)| r == ring).fold(
            (0.0f64, 0usize),
            |(s, n), (p, _)| {
                let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt().max(1e-6);
                (s + f64::from(p[2] / r), n + 1)
            },
        );
        sum / n.max(1) as f64
    };
    let lowest_first = mean_elevation(min) <= mean_elevation(max);
    Ok(rings
        .iter()
        .map(|&r| if lowest_first { height - 1 - r } else { r })
        .collect())
}

fn process(
    job: &Job,
    params: &PreprocessParams,
    rows_from_ring: bool,
    file: &Path,
    topics: (&str, &str),
) -> Result<(Frame, FrameStats)> {
    let bad = |topic: &str, stamp: i64, e: String| {
        Error::invalid_frame(
            file,
            job.index,
            format!("topic {topic}, {}: {e}", at(stamp)),
        )
    };
    let pts = job
        .cloud
        .points()
        .map_err(|e| bad(topics.0, job.stamp, e))?;
    let (image, _) = &*job.image;
    let rgb = image
        .to_rgb()
        .map_err(|e| bad(topics.1, image.stamp_ns, e))?;
    let range = if rows_from_ring {
        let rings = pts.rings.as_deref().ok_or_else(|| {
            bad(
                topics.0,
                job.stamp,
                format!(
                    "--rows-from ring: the cloud has no ring field (fields: {})",
                    job.cloud.field_names().join(", ")
                ),
            )
        })?;
        let rows = rows_of_rings(&pts.points, rings, params.projection.height)
            .map_err(|e| bad(topics.0, job.stamp, e))?;
        liploc_lidar::project_rows(&pts.points, Some(&rows), &params.projection)
    } else {
        project(&pts.points, &params.projection)
    };
    let stats = FrameStats {
        points: (pts.points.len() + pts.non_finite_dropped) as u64,
        non_finite_dropped: pts.non_finite_dropped as u64,
        valid_pixels: range.range_m.iter().filter(|&&r| r > 0.0).count() as u64,
        pixels: range.range_m.len() as u64,
    };
    let frame = Frame {
        index: job.index,
        timestamp_ns: job.stamp as u64,
        range,
        camera: resize_rgb(
            &rgb,
            params.camera_width,
            params.camera_height,
            params.camera_resize,
        ),
        pose: job.pose,
    };
    Ok((frame, stats))
}

/// What a run found in the recording, beside the frames file's own figures.
pub struct BagOutcome {
    pub outcome: Outcome,
    pub pairing: PairingStats,
    pub lidar_topic: String,
    pub camera_topic: String,
    pub pose_topic: Option<String>,
}

/// Convert the selected scans of a recording into `out` (atomically). `progress` is
/// called with the number of frames written so far; `total` first gets their count.
pub fn run_bag(
    o: &BagOptions,
    params: &PreprocessParams,
    selection: &Selection,
    out: &Path,
    total: impl FnOnce(usize),
    mut progress: impl FnMut(usize),
) -> Result<BagOutcome> {
    params
        .projection
        .validate()
        .map_err(|m| Error::Usage(format!("bad projection parameters: {m}")))?;
    let rec = Recording::open(&o.bag)?;
    let topics = pick_topics(&rec, o)?;
    let index = first_pass(&rec, &topics, o)?;
    let lidar_frame = index.scans[0].1.trim_start_matches('/').to_string();
    let mut params = *params;
    if o.crop_to_camera {
        let (_, k) = index.intrinsics.clone().ok_or_else(|| {
            Error::Usage(format!(
                "--crop camera needs the camera's CameraInfo; {} has none beside {}",
                rec.path.display(),
                topics.camera.name
            ))
        })?;
        let iso = match (o.lidar_to_camera, lidar_to_camera(&index, &lidar_frame)) {
            (Some([x, y, z, qx, qy, qz, qw]), _) => Isometry3::from_parts(
                Translation3::new(x, y, z),
                UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(qw, qx, qy, qz)),
            ),
            (None, Some(rows)) => {
                let m = Pose::from_rows(rows.try_into().expect("3 x 4")).matrix4();
                Isometry3::from_parts(
                    Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
                    UnitQuaternion::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned()),
                )
            }
            (None, None) => {
                return Err(Error::Usage(format!(
                    "--crop camera needs the LiDAR -> camera transform: /tf_static of {} links no {} to {}; give it with --lidar-to-camera",
                    rec.path.display(),
                    lidar_frame,
                    index.camera_frame.as_deref().unwrap_or("(no camera frame)")
                )))
            }
        };
        let crop = camera_crop(&params.projection, &k.k, (k.width, k.height), &iso)
            .map_err(|e| Error::invalid(&rec.path, format!("--crop camera: {e}")))?;
        params.projection.crop = Some(crop);
    }
    let params = &params;
    let pairs = pair(&index.scans, &index.images, o.max_dt_ns);
    // The frame number is the scan's position on its topic.
    let selected: Vec<usize> = (0..index.scans.len())
        .filter(|&k| {
            selection
                .frames
                .is_none_or(|(a, b)| (k as u64) >= a && (k as u64) < b)
        })
        .filter(|&k| {
            selection
                .shard
                .is_none_or(|(i, n)| k as u64 % u64::from(n) == u64::from(i))
        })
        .collect();
    let poses: Vec<Option<Pose>> = selected
        .iter()
        .map(|&k| index.pose_at(index.scans[k].0, &lidar_frame))
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| Error::invalid(&rec.path, e))?;
    let pairing = stats_of(&index, &pairs, &selected, &poses);
    let wanted: Vec<usize> = selected
        .iter()
        .copied()
        .filter(|&k| pairs[k].is_some())
        .collect();
    if wanted.is_empty() {
        return Err(Error::invalid(
            &rec.path,
            format!(
                "no scan of {} has an image on {} within {} ms (--max-dt); {} scans from {} to {}, {} images from {} to {}",
                topics.lidar.name,
                topics.camera.name,
                o.max_dt_ns as f64 * 1e-6,
                index.scans.len(),
                at(index.scans[0].0),
                at(index.scans.last().expect("non-empty").0),
                index.images.len(),
                at(index.images[0]),
                at(*index.images.last().expect("non-empty")),
            ),
        ));
    }
    if let Some(&k) = wanted.iter().find(|&&k| index.scans[k].0 < 0) {
        return Err(Error::invalid(
            &rec.path,
            format!(
                "topic {}: scan {k} has a negative {}",
                topics.lidar.name,
                at(index.scans[k].0)
            ),
        ));
    }
    total(wanted.len());
    let pose_of: HashMap<usize, Option<Pose>> = selected
        .iter()
        .copied()
        .zip(poses.iter().copied())
        .collect();
    // Images each wanted scan needs, and how many scans share each.
    let mut uses: HashMap<usize, usize> = HashMap::new();
    for &k in &wanted {
        *uses.entry(pairs[k].expect("wanted")).or_default() += 1;
    }
    let wanted_set: std::collections::HashSet<usize> = wanted.iter().copied().collect();

    let mut writer = FramesWriter::create(out)?;
    let mut combined = CombinedHash::default();
    let mut total_stats = FrameStats::default();
    let batch = (rayon::current_num_threads() * 8).max(8);
    // Decoded halves waiting for their partner, and whole jobs waiting for their turn.
    let mut clouds: BTreeMap<usize, (Cloud, String)> = BTreeMap::new();
    let mut images: HashMap<usize, std::sync::Arc<(CameraImage, String)>> = HashMap::new();
    let mut ready: BTreeMap<usize, Job> = BTreeMap::new();
    let mut next = 0; // position in `wanted` of the next frame to write
    let (mut scan_no, mut image_no) = (0usize, 0usize);
    let file_of_first = rec.files[0].clone();
    let lidar_name = topics.lidar.name.clone();
    let camera_name = topics.camera.name.clone();

    let mut flush = |ready: &mut BTreeMap<usize, Job>,
                     next: &mut usize,
                     writer: &mut FramesWriter,
                     combined: &mut CombinedHash,
                     total_stats: &mut FrameStats,
                     all: bool|
     -> Result<()> {
        loop {
            // The run of jobs in frame order from `next` on.
            let run: Vec<usize> = wanted[*next..]
                .iter()
                .take_while(|k| ready.contains_key(k))
                .take(batch)
                .copied()
                .collect();
            if run.is_empty() || (run.len() < batch && !all) {
                return Ok(());
            }
            let jobs: Vec<Job> = run
                .iter()
                .map(|k| ready.remove(k).expect("ready"))
                .collect();
            let results: Vec<Result<(Frame, FrameStats)>> = jobs
                .par_iter()
                .map(|j| {
                    let names = (lidar_name.as_str(), camera_name.as_str());
                    process(j, params, o.rows_from_ring, &file_of_first, names)
                })
                .collect();
            for (job, r) in jobs.iter().zip(results) {
                let (frame, stats) = r?;
                combined.add(&format!("{lidar_name}#{}", job.index), &job.cloud_hash);
                combined.add(
                    &format!("{camera_name}@{}", job.image.0.stamp_ns),
                    &job.image.1,
                );
                writer.write_frame(&frame)?;
                *total_stats += stats;
            }
            *next += run.len();
            progress(*next);
        }
    };

    let names = [topics.lidar.name.as_str(), topics.camera.name.as_str()];
    rec.for_each(&names, |m| {
        let fail = |e: String| decode_error(m.file, m.topic, m.log_time_ns, e);
        if m.topic == lidar_name {
            let k = scan_no;
            scan_no += 1;
            if !wanted_set.contains(&k) {
                return Ok(());
            }
            let cloud = decode_cloud(m.encoding, m.data).map_err(fail)?;
            clouds.insert(k, (cloud, hash_bytes(m.data)));
        } else {
            let j = image_no;
            image_no += 1;
            if !uses.contains_key(&j) {
                return Ok(());
            }
            let img = camera::decode_camera(m.msg_type, m.encoding, m.data).map_err(fail)?;
            images.insert(j, std::sync::Arc::new((img, hash_bytes(m.data))));
        }
        // Pair what has both halves.
        let complete: Vec<usize> = clouds
            .keys()
            .copied()
            .filter(|k| images.contains_key(&pairs[*k].expect("wanted")))
            .collect();
        for k in complete {
            let (cloud, cloud_hash) = clouds.remove(&k).expect("listed");
            let j = pairs[k].expect("wanted");
            let image = images[&j].clone();
            let left = uses.get_mut(&j).expect("used");
            *left -= 1;
            if *left == 0 {
                images.remove(&j);
            }
            ready.insert(
                k,
                Job {
                    index: k as u64,
                    stamp: index.scans[k].0,
                    cloud,
                    cloud_hash,
                    image,
                    pose: pose_of[&k],
                },
            );
        }
        flush(
            &mut ready,
            &mut next,
            &mut writer,
            &mut combined,
            &mut total_stats,
            false,
        )
    })?;
    flush(
        &mut ready,
        &mut next,
        &mut writer,
        &mut combined,
        &mut total_stats,
        true,
    )?;
    if next != wanted.len() {
        // A second pass that finds fewer messages than the first: the file changed.
        return Err(Error::invalid(
            &rec.path,
            format!(
                "read {next} of {} paired frames: the recording changed while it was read",
                wanted.len()
            ),
        ));
    }

    // Rows from rings make other range images: recorded where later stages compare.
    let preprocessing = {
        let mut v = params.to_json();
        if o.rows_from_ring {
            v["rows_from"] = "ring".into();
        }
        v
    };
    let mut provenance = Provenance::new(
        TOOL,
        env!("CARGO_PKG_VERSION"),
        serde_json::json!({
            "preprocessing": preprocessing,
            "frames": selection.frames,
            "shard": selection.shard,
            "rosbag": {
                "files": rec.files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>(),
                "lidar_topic": topics.lidar.name,
                "lidar_frame": lidar_frame,
                "camera_topic": topics.camera.name,
                "camera_type": topics.camera.msg_type,
                "camera_frame": index.camera_frame,
                "camera_info_topic": topics.info.map(|t| &t.name),
                "camera_intrinsics": index.intrinsics.as_ref().map(|(_, k)| serde_json::json!({"width": k.width, "height": k.height, "k": k.k})),
                "pose_topic": topics.pose.map(|t| &t.name),
                "pose_type": topics.pose.map(|t| &t.msg_type),
                "lidar_to_camera": lidar_to_camera(&index, &lidar_frame),
                "lidar_to_camera_flag": o.lidar_to_camera,
                "max_dt_ms": o.max_dt_ns as f64 * 1e-6,
                "rows_from": if o.rows_from_ring { "ring" } else { "elevation" },
                "pairing": pairing,
                // Scans (by position on the LiDAR topic) without an image within --max-dt.
                "scans_without_image": selected.iter().filter(|&&k| pairs[k].is_none()).collect::<Vec<_>>(),
            },
        }),
    );
    provenance.inputs.push(liploc_core::provenance::InputHash {
        path: format!(
            "{} ({} scans + images of {} and {})",
            rec.path.display(),
            wanted.len(),
            topics.lidar.name,
            topics.camera.name
        ),
        blake3: combined.finish(),
    });
    let sequence = rec
        .path
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let meta = FramesMeta {
        format: String::new(),
        dataset: liploc_datasets::DatasetKind::Rosbag.name().to_string(),
        sequence,
        source_root: rec.path.display().to_string(),
        frame_count: 0,
        frames_without_pose: 0,
        frame_indices: Vec::new(),
        timestamps_ns: Vec::new(),
        preprocessing,
        ground_axes: [0, 1],
        pose_frame: index.pose_frame(&lidar_frame),
        shard: selection.shard.map(|(i, n)| [i, n]),
        stats: {
            let mut stats = serde_json::to_value(total_stats).expect("stats serialise");
            stats["scans_without_image"] = pairing.scans_without_image.into();
            stats["images"] = pairing.images.into();
            stats["max_abs_offset_ms"] = pairing.max_abs_offset_ms.into();
            stats
        },
        provenance,
    };
    let meta = writer.finish(meta)?;
    Ok(BagOutcome {
        outcome: Outcome {
            meta,
            stats: total_stats,
        },
        pairing,
        lidar_topic: topics.lidar.name.clone(),
        camera_topic: topics.camera.name.clone(),
        pose_topic: topics.pose.map(|t| t.name.clone()),
    })
}

/// The camera's pose in the LiDAR's frame from `/tf_static`, as a row-major 3 x 4, when
/// the static tree links the two.
fn lidar_to_camera(index: &Index, lidar_frame: &str) -> Option<Vec<f64>> {
    let camera = index.camera_frame.as_deref()?.trim_start_matches('/');
    let root = index.statics.root_of(lidar_frame)?;
    let l = index.statics.lookup(&root, lidar_frame, 0).ok()??;
    let c = index.statics.lookup(&root, camera, 0).ok()??;
    Some(to_pose(&(l.inverse() * c)).rows.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_image_within_max_dt() {
        let scans: Vec<(i64, String)> = [100, 200, 300, 400]
            .iter()
            .map(|&t| (t, String::new()))
            .collect();
        // 200 is 5 from 195 and 5 from 205: the earlier wins; 400 has none within 20.
        let images = [95, 195, 205, 310, 460];
        assert_eq!(
            pair(&scans, &images, 20),
            vec![Some(0), Some(1), Some(3), None]
        );
        assert_eq!(pair(&scans, &[], 20), vec![None; 4]);
    }

    /// KITTI's rig (the synthetic one: the camera 0.27 m ahead of the LiDAR, looking
    /// along its x axis; K of KITTI's left camera at half size), by hand: the horizontal
    /// half-angles atan(310.3 / 359.4) = 40.8 deg either side of the axis give columns
    /// 450 -+ 40.8 / 360 x 900 = 348 .. 552; the vertical ones, atan(92.6 / 359.4) = 14.4
    /// deg up (above the sensor's +3: row 0) and atan(95.4 / 359.4) = 14.9 deg down, row
    /// (1 - (25 - 14.9) / 28) x 64 = 40.9.
    #[test]
    fn camera_crop_of_a_kitti_like_rig() {
        let k = [359.428, 0.0, 310.3, 0.0, 359.428, 92.6, 0.0, 0.0, 1.0];
        // Camera axes: z forward = LiDAR x, x right = LiDAR -y, y down = LiDAR -z.
        let r = nalgebra::Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let lidar_from_camera = |yaw: f64| {
            Isometry3::from_parts(
                Translation3::new(0.27, 0.0, -0.08),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw) * UnitQuaternion::from_matrix(&r),
            )
        };
        let p = ProjectionParams::uncropped();
        let c = camera_crop(&p, &k, (620, 188), &lidar_from_camera(0.0)).unwrap();
        assert_eq!((c.row_start, c.row_end), (0, 41), "{c:?}");
        assert!(
            (347..=349).contains(&c.col_start) && (551..=553).contains(&c.col_end),
            "{c:?}"
        );
        // The camera turned 90 deg to the LiDAR's left (+y): yaw -90 deg, columns about 225.
        let c = camera_crop(
            &p,
            &k,
            (620, 188),
            &lidar_from_camera(std::f64::consts::FRAC_PI_2),
        )
        .unwrap();
        assert!(
            (122..=124).contains(&c.col_start) && (326..=328).contains(&c.col_end),
            "{c:?}"
        );
        // Looking backwards: across the seam, refused.
        let e =
            camera_crop(&p, &k, (620, 188), &lidar_from_camera(std::f64::consts::PI)).unwrap_err();
        assert!(e.contains("seam"), "{e}");
    }

    /// A VLP-16 (16 rows over +15 to -15 deg): points at +10, 0 and -10 deg elevation on
    /// rings 15, 8 and 0 (Velodyne's order, ring 0 the lowest beam) go to rows 0, 7, 15,
    /// where their elevations would give rows 2, 8, 13 ((1 - (el + 15) / 30) x 16,
    /// floored); numbered the other way (Ouster's, ring 0 the highest) the same rows.
    #[test]
    fn rows_from_rings_in_either_numbering() {
        let at = |el: f32| {
            [
                10.0 * el.to_radians().cos(),
                0.0,
                10.0 * el.to_radians().sin(),
                0.0,
            ]
        };
        let pts = [at(10.0), at(0.0), at(-10.0)];
        assert_eq!(
            rows_of_rings(&pts, &[15, 8, 0], 16).unwrap(),
            vec![0, 7, 15]
        );
        assert_eq!(
            rows_of_rings(&pts, &[0, 7, 15], 16).unwrap(),
            vec![0, 7, 15]
        );
        let p = LidarModel::Vlp16.projection();
        let by_elevation: Vec<u32> = pts
            .iter()
            .map(|q| liploc_lidar::pixel_of(&p, q[0], q[1], q[2], 10.0).0)
            .collect();
        assert_eq!(by_elevation, vec![2, 8, 13]);
        let e = rows_of_rings(&pts, &[0, 8, 16], 16).unwrap_err();
        assert!(e.contains("ring 16") && e.contains("16 rows"), "{e}");
    }

    #[test]
    fn hdl64e_preset_is_the_release_projection() {
        assert_eq!(LidarModel::Hdl64e.projection(), ProjectionParams::default());
        liploc_core::names::assert_names_round_trip::<LidarModel>();
        let p = LidarModel::Os1_128.projection();
        assert_eq!((p.output_size(), p.fov_up_deg), ((300, 64), 22.5));
    }
}
