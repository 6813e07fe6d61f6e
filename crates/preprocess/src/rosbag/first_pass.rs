//! The first pass over a recording: its topics chosen, every scan's and image's stamp,
//! the camera's intrinsics, the static transforms and the (small) pose messages read;
//! from them each scan's image and pose.

use super::BagOptions;
use liploc_core::{Error, Pose, Result};
use liploc_rosbag::camera::{self, Intrinsics};
use liploc_rosbag::poses::{self, seconds, to_pose, Enu, PoseMessage, TfTree, Track};
use liploc_rosbag::wire::header_of;
use liploc_rosbag::{Recording, Topic, POINT_CLOUD2};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use serde::Serialize;
use std::path::Path;

/// The topic of one of `types` that `chosen` names, or the only one there is.
pub(super) fn pick<'a>(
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
pub(super) enum PoseSource {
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
pub(super) struct Index {
    pub(super) scans: Vec<(i64, String)>,
    pub(super) images: Vec<i64>,
    pub(super) camera_frame: Option<String>,
    pub(super) raw_size: Option<(u32, u32, i64)>,
    pub(super) intrinsics: Option<(String, Intrinsics)>,
    pub(super) statics: TfTree,
    pub(super) has_static: bool,
    pub(super) poses: PoseSource,
}

/// A message time for errors: the stamp, in seconds.
pub(super) fn at(stamp_ns: i64) -> String {
    format!("stamp {} s", seconds(stamp_ns))
}

pub(super) fn decode_error(file: &Path, topic: &str, stamp: u64, e: String) -> Error {
    Error::invalid(
        file,
        format!(
            "topic {topic}, message logged at {} s: {e}",
            seconds(stamp as i64)
        ),
    )
}

/// Stamps must not go backwards within a topic.
pub(super) fn check_order(file: &Path, topic: &str, last: Option<i64>, stamp: i64) -> Result<()> {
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
pub(super) struct Topics<'a> {
    pub(super) lidar: &'a Topic,
    pub(super) camera: &'a Topic,
    pub(super) info: Option<&'a Topic>,
    pub(super) pose: Option<&'a Topic>,
    pub(super) tf_static: Option<&'a Topic>,
}

pub(super) fn pick_topics<'a>(rec: &'a Recording, o: &BagOptions) -> Result<Topics<'a>> {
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

pub(super) fn first_pass(rec: &Recording, t: &Topics<'_>, o: &BagOptions) -> Result<Index> {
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
pub(super) fn pair(scans: &[(i64, String)], images: &[i64], max_dt_ns: i64) -> Vec<Option<usize>> {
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
    pub(super) fn pose_at(
        &self,
        stamp: i64,
        lidar_frame: &str,
    ) -> std::result::Result<Option<Pose>, String> {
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

    pub(super) fn pose_frame(&self, lidar_frame: &str) -> String {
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

pub(super) fn stats_of(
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

/// The camera's pose in the LiDAR's frame from `/tf_static`, as a row-major 3 x 4, when
/// the static tree links the two.
pub(super) fn lidar_to_camera(index: &Index, lidar_frame: &str) -> Option<Vec<f64>> {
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
}
