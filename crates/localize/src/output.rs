//! What liploc-localize writes into its output directory (`liploc.localization/1`):
//!
//! - `poses.jsonl`: one JSON object per query, in query order (fields in
//!   docs/formats.md): its name, frame and time, the estimate (pose of the best map
//!   entry), the top-K candidates with poses, scores and source drive, and the ground
//!   truth and ground-plane error where the query carries a pose;
//! - `localization.mcap`: per query at its time, the image on `/camera/image`
//!   (`foxglove.RawImage`, `rgb8`), the estimate on `/localization/pose` and the ground
//!   truth on `/ground_truth/pose` (`foxglove.PoseInFrame`, frame `world`); once at the
//!   first query's time, the map's poses on `/map/poses` (`foxglove.PosesInFrame`); a
//!   metadata record `liploc.localization` with the run record (less its timings);
//! - `localization.json`: the run record: format, parameters, inputs with hashes,
//!   summary.

use crate::{estimate, Candidate, Queries};
use liploc_core::error::{Error, Result};
use liploc_core::format::FormatTag;
use liploc_core::foxglove::{self, PosesInFrame, Timestamp};
use liploc_core::map::Map;
use liploc_core::pose::Pose;
use liploc_core::recall::Distance;
use prost::Message as _;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

pub const LOCALIZATION_FORMAT: FormatTag = FormatTag::new("liploc.localization", 1);
pub const POSES_FILE: &str = "poses.jsonl";
pub const MCAP_FILE: &str = "localization.mcap";
pub const RECORD_FILE: &str = "localization.json";
pub const TOPIC_IMAGE: &str = "/camera/image";
pub const TOPIC_ESTIMATE: &str = "/localization/pose";
pub const TOPIC_GROUND_TRUTH: &str = "/ground_truth/pose";
pub const TOPIC_MAP: &str = "/map/poses";

/// Distance at which a placement counts as right (the paper's 20 m).
pub const SUCCESS_M: f64 = 20.0;

fn pose_json(p: &Pose) -> Value {
    json!({"position": p.translation(), "orientation_xyzw": p.quaternion_xyzw()})
}

/// The `poses.jsonl` object of query `i`.
pub fn query_line(map: &Map, queries: &Queries, i: usize, candidates: &[Candidate]) -> Value {
    let q = &queries.list[i];
    let entry = |rank: usize, c: &Candidate| {
        let drive = &map.drives[map.drive_of[c.entry]];
        let mut v = json!({
            "rank": rank,
            "map_entry": c.entry,
            "dataset": drive.dataset,
            "sequence": drive.sequence,
            "frame": map.frames[c.entry],
            "score": c.score,
        });
        if let Some(p) = map.poses[c.entry] {
            v.as_object_mut()
                .unwrap()
                .extend(pose_json(&p).as_object().unwrap().clone());
        }
        v
    };
    let est = estimate(map, candidates);
    let error = match (est, q.ground_truth) {
        (Some(e), Some(g)) => {
            Some(Distance::Ground.between(&e.translation(), &g.translation(), map.ground_axes))
        }
        _ => None,
    };
    json!({
        "query": i,
        "name": q.name,
        "frame": match q.source { crate::QuerySource::Frame(f) => Some(f), _ => None },
        "timestamp_ns": q.timestamp_ns,
        "estimate": candidates.first().map(|c| entry(1, c)),
        "candidates": candidates.iter().enumerate().map(|(r, c)| entry(r + 1, c)).collect::<Vec<_>>(),
        "ground_truth": q.ground_truth.as_ref().map(pose_json),
        "error_m": error,
    })
}

/// Figures over the queries with a ground truth.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Summary {
    pub queries: usize,
    pub with_ground_truth: usize,
    /// Of those, placed within [`SUCCESS_M`] (ground plane).
    pub within_20m: usize,
    pub median_error_m: Option<f64>,
}

/// Write `poses.jsonl`, `localization.mcap` and `localization.json` into `dir` (a fresh
/// directory the caller moves into place). `record` is the run record without its
/// summary.
pub fn write_outputs(
    dir: &Path,
    map: &Map,
    queries: &Queries,
    results: &[Vec<Candidate>],
    mut record: Value,
) -> Result<Summary> {
    assert_eq!(results.len(), queries.len(), "one result per query");
    let mut errors = Vec::new();
    let lines_path = dir.join(POSES_FILE);
    let file = std::fs::File::create(&lines_path).map_err(|e| Error::io(&lines_path, e))?;
    let mut lines = std::io::BufWriter::new(file);
    for (i, candidates) in results.iter().enumerate() {
        let line = query_line(map, queries, i, candidates);
        if let Some(e) = line["error_m"].as_f64() {
            errors.push(e);
        }
        writeln!(lines, "{line}").map_err(|e| Error::io(&lines_path, e))?;
    }
    lines.flush().map_err(|e| Error::io(&lines_path, e))?;
    errors.sort_by(f64::total_cmp);
    let summary = Summary {
        queries: queries.len(),
        with_ground_truth: errors.len(),
        within_20m: errors.iter().filter(|&&e| e <= SUCCESS_M).count(),
        median_error_m: (!errors.is_empty()).then(|| errors[errors.len() / 2]),
    };
    record["format"] = LOCALIZATION_FORMAT.to_string().into();
    record["summary"] = serde_json::to_value(&summary).expect("serialises");
    write_mcap(&dir.join(MCAP_FILE), map, queries, results, &record)?;
    let record_path = dir.join(RECORD_FILE);
    let text = serde_json::to_string_pretty(&record).expect("serialises") + "\n";
    std::fs::write(&record_path, text).map_err(|e| Error::io(&record_path, e))?;
    Ok(summary)
}

fn write_mcap(
    path: &Path,
    map: &Map,
    queries: &Queries,
    results: &[Vec<Candidate>],
    record: &Value,
) -> Result<()> {
    let err = |e: mcap::McapError| Error::invalid(path, format!("MCAP: {e}"));
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .profile("")
        .library(format!("liploc-localize {}", env!("CARGO_PKG_VERSION")))
        .create(std::io::BufWriter::new(file))
        .map_err(err)?;
    let raw = w
        .add_schema(
            "foxglove.RawImage",
            "protobuf",
            &foxglove::raw_image_schema(),
        )
        .map_err(err)?;
    let pose = w
        .add_schema(
            "foxglove.PoseInFrame",
            "protobuf",
            &foxglove::pose_in_frame_schema(),
        )
        .map_err(err)?;
    let poses = w
        .add_schema(
            "foxglove.PosesInFrame",
            "protobuf",
            &foxglove::poses_in_frame_schema(),
        )
        .map_err(err)?;
    let none = BTreeMap::new();
    let image_ch = w
        .add_channel(raw, TOPIC_IMAGE, "protobuf", &none)
        .map_err(err)?;
    let estimate_ch = w
        .add_channel(pose, TOPIC_ESTIMATE, "protobuf", &none)
        .map_err(err)?;
    let has_truth = queries.list.iter().any(|q| q.ground_truth.is_some());
    let truth_ch = if has_truth {
        Some(
            w.add_channel(pose, TOPIC_GROUND_TRUTH, "protobuf", &none)
                .map_err(err)?,
        )
    } else {
        None
    };
    let map_ch = w
        .add_channel(poses, TOPIC_MAP, "protobuf", &none)
        .map_err(err)?;
    let put = |w: &mut mcap::Writer<_>, channel_id, sequence: usize, ts, bytes: Vec<u8>| {
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: sequence as u32,
                log_time: ts,
                publish_time: ts,
            },
            &bytes,
        )
        .map_err(err)
    };
    let t0 = queries.list.first().map_or(0, |q| q.timestamp_ns);
    let map_poses = PosesInFrame {
        timestamp: Some(Timestamp::from_nanos(t0)),
        frame_id: "world".into(),
        poses: map
            .poses
            .iter()
            .flatten()
            .map(foxglove::foxglove_pose)
            .collect(),
    };
    put(&mut w, map_ch, 0, t0, map_poses.encode_to_vec())?;
    queries.for_each_image(|i, img| {
        let q = &queries.list[i];
        let ts = q.timestamp_ns;
        put(
            &mut w,
            image_ch,
            i,
            ts,
            foxglove::rgb_image(&img, ts, "camera").encode_to_vec(),
        )?;
        if let Some(e) = estimate(map, &results[i]) {
            put(
                &mut w,
                estimate_ch,
                i,
                ts,
                foxglove::pose_in_frame(&e, ts, "world").encode_to_vec(),
            )?;
        }
        if let (Some(ch), Some(g)) = (truth_ch, q.ground_truth) {
            put(
                &mut w,
                ch,
                i,
                ts,
                foxglove::pose_in_frame(&g, ts, "world").encode_to_vec(),
            )?;
        }
        Ok(())
    })?;
    let mut meta = BTreeMap::new();
    meta.insert("format".to_string(), LOCALIZATION_FORMAT.name.to_string());
    meta.insert(
        "version".to_string(),
        LOCALIZATION_FORMAT.version.to_string(),
    );
    // Without the timings (localization.json has them): the same inputs give the same
    // MCAP bytes, so a rerun after a kill is checked for identity.
    let mut record = record.clone();
    if let Some(r) = record.as_object_mut() {
        r.remove("timing_s");
    }
    meta.insert("record".to_string(), record.to_string());
    w.write_metadata(&mcap::records::Metadata {
        name: LOCALIZATION_FORMAT.name.to_string(),
        metadata: meta,
    })
    .map_err(err)?;
    w.finish().map_err(err)?;
    let mut buf = w.into_inner();
    buf.flush().map_err(|e| Error::io(path, e))?;
    Ok(())
}
