//! A robot's recording -> one frames MCAP: each LiDAR scan of a ROS bag paired with the
//! camera image nearest in time, its pose interpolated at the scan's stamp, and made into
//! the same range image and camera image as a dataset's frame.
//!
//! The bag is read twice, streaming: first the stamps of every scan and image and the
//! (small) pose messages, from which the pairs are chosen; then the scans and images
//! themselves, each pair processed as soon as both halves have arrived. Memory holds the
//! messages between a scan and its image, not the recording.

mod first_pass;
mod sensor;

pub use first_pass::PairingStats;
pub use sensor::{camera_crop, rows_of_rings, LidarModel};

use crate::{resize_rgb, FrameStats, Outcome, PreprocessParams, Selection, TOOL};
use first_pass::{at, decode_error, first_pass, lidar_to_camera, pair, pick_topics, stats_of};
use liploc_core::frames::{Frame, FramesMeta, FramesWriter};
use liploc_core::names::Named;
use liploc_core::provenance::{hash_bytes, CombinedHash, Provenance};
use liploc_core::{Error, Pose, Result};
use liploc_lidar::project;
use liploc_rosbag::camera::{self, CameraImage};
use liploc_rosbag::cloud::{decode_cloud, Cloud};
use liploc_rosbag::Recording;
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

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

/// One frame's messages, decoded, waiting for processing.
struct Job {
    index: u64,
    stamp: i64,
    cloud: Cloud,
    cloud_hash: String,
    image: std::sync::Arc<(CameraImage, String)>,
    pose: Option<Pose>,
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
