//! What liploc-localize writes into its output directory (`liploc.localization/1`):
//!
//! - `poses.jsonl`: one JSON object per query, in query order (fields in
//!   docs/formats.md): its name, frame and time, the estimate (pose of the best map
//!   entry), the top-K candidates with poses, scores and source drive, and the ground
//!   truth and ground-plane error where the query carries a pose;
//! - `localization.mcap`: per query at its time, the image on `/camera/image`
//!   (`foxglove.RawImage`, `rgb8`), the estimate on `/localization/pose` and the ground
//!   truth on `/ground_truth/pose` (`foxglove.PoseInFrame`, frame `world`); once at the
//!   first query's time, the map's poses on `/map/poses` (`foxglove.PosesInFrame`); where
//!   a query has a ground truth, its placement error on `/localization/error` (JSON,
//!   [`ERROR_SCHEMA`]: `error_m`, `within_20m`, `query`, for a plot panel); a
//!   metadata record `liploc.localization` with the run record (less its timings);
//! - `localization.json`: the run record: format, parameters, inputs with hashes,
//!   summary.

use crate::{estimate, Candidate, Queries};
use liploc_core::format::FormatTag;
use liploc_core::foxglove::{self, PosesInFrame, Schema, Timestamp};
use liploc_core::map::{Map, MapDrive};
use liploc_core::mcap_out::McapOut;
use liploc_core::pose::Pose;
use liploc_core::provenance::Provenance;
use liploc_io::error::{Error, Result};
use liploc_metrics::recall::Distance;
use prost::Message as _;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

pub const LOCALIZATION_FORMAT: FormatTag = FormatTag::new("liploc.localization", 1);
pub const POSES_FILE: &str = "poses.jsonl";
pub const MCAP_FILE: &str = "localization.mcap";
pub const RECORD_FILE: &str = "localization.json";
pub const TOPIC_IMAGE: &str = "/camera/image";
pub const TOPIC_ESTIMATE: &str = "/localization/pose";
pub const TOPIC_GROUND_TRUTH: &str = "/ground_truth/pose";
pub const TOPIC_MAP: &str = "/map/poses";
pub const TOPIC_ERROR: &str = "/localization/error";

/// The JSON Schema of a `/localization/error` message.
pub const ERROR_SCHEMA: &str = r#"{"title": "liploc.LocalizationError", "type": "object", "properties": {"query": {"type": "integer", "description": "query number"}, "error_m": {"type": "number", "description": "ground-plane distance from the estimate to the ground truth (m)"}, "within_20m": {"type": "boolean", "description": "error_m <= 20"}}}"#;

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

/// `localization.json`, the run record (also in the MCAP's metadata, less its timings).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LocalizationRecord {
    /// `liploc.localization/1`.
    pub format: String,
    pub checkpoint: PathBuf,
    /// blake3 of the weights file used.
    pub checkpoint_hash: String,
    pub map: PathBuf,
    pub map_entries: usize,
    pub map_drives: Vec<MapDrive>,
    /// `frames` (a frames MCAP) or `images` (camera images).
    pub queries_from: String,
    pub query_count: usize,
    pub ground_axes: [usize; 2],
    pub timing_s: Timing,
    pub provenance: Provenance,
    /// Filled in by [`write_outputs`].
    pub summary: Option<Summary>,
}

/// Wall time of the phases (s): the map read and its index made ready, the queries
/// embedded, the search.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Timing {
    /// Absent from records written before it was measured.
    #[serde(default)]
    pub open: f64,
    pub embed: f64,
    pub search: f64,
}

/// Figures over the queries with a ground truth.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Summary {
    pub queries: usize,
    pub with_ground_truth: usize,
    /// Of those, placed within [`SUCCESS_M`] (ground plane).
    pub within_20m: usize,
    pub median_error_m: Option<f64>,
}

/// Write `poses.jsonl`, `localization.mcap` and `localization.json` into `dir` (a fresh
/// directory the caller moves into place). `record` is the run record; its format and
/// summary are filled in here.
pub fn write_outputs(
    dir: &Path,
    map: &Map,
    queries: &Queries,
    results: &[Vec<Candidate>],
    mut record: LocalizationRecord,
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
    record.format = LOCALIZATION_FORMAT.to_string();
    record.summary = Some(summary.clone());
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
    record: &LocalizationRecord,
) -> Result<()> {
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let library = format!("liploc-localize {}", env!("CARGO_PKG_VERSION"));
    let mut w = McapOut::new(path, std::io::BufWriter::new(file), &library)?;
    let image_ch = w.channel(TOPIC_IMAGE, Schema::RawImage)?;
    let estimate_ch = w.channel(TOPIC_ESTIMATE, Schema::PoseInFrame)?;
    let has_truth = queries.list.iter().any(|q| q.ground_truth.is_some());
    let truth_ch = if has_truth {
        Some(w.channel(TOPIC_GROUND_TRUTH, Schema::PoseInFrame)?)
    } else {
        None
    };
    let map_ch = w.channel(TOPIC_MAP, Schema::PosesInFrame)?;
    let error_ch = if has_truth {
        Some(w.json_channel(TOPIC_ERROR, "liploc.LocalizationError", ERROR_SCHEMA)?)
    } else {
        None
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
    w.put(map_ch, 0, t0, &map_poses.encode_to_vec())?;
    queries.for_each_image(|i, img| {
        let q = &queries.list[i];
        let (ts, seq) = (q.timestamp_ns, i as u32);
        let image = foxglove::rgb_image(&img, ts, "camera");
        w.put(image_ch, seq, ts, &image.encode_to_vec())?;
        let est = estimate(map, &results[i]);
        if let Some(e) = est {
            let pose = foxglove::pose_in_frame(&e, ts, "world");
            w.put(estimate_ch, seq, ts, &pose.encode_to_vec())?;
        }
        if let (Some(ch), Some(g)) = (truth_ch, q.ground_truth) {
            let pose = foxglove::pose_in_frame(&g, ts, "world");
            w.put(ch, seq, ts, &pose.encode_to_vec())?;
        }
        if let (Some(ch), Some(e), Some(g)) = (error_ch, est, q.ground_truth) {
            let error =
                Distance::Ground.between(&e.translation(), &g.translation(), map.ground_axes);
            let message = json!({"query": i, "error_m": error, "within_20m": error <= SUCCESS_M});
            w.put(ch, seq, ts, message.to_string().as_bytes())?;
        }
        Ok(())
    })?;
    // Without the timings (localization.json has them): the same inputs give the same
    // MCAP bytes, so a rerun after a kill is checked for identity.
    let mut record = serde_json::to_value(record).expect("serialises");
    if let Some(r) = record.as_object_mut() {
        r.remove("timing_s");
    }
    let fields = BTreeMap::from([("record".to_string(), record.to_string())]);
    w.metadata(LOCALIZATION_FORMAT, LOCALIZATION_FORMAT.version, fields)?;
    w.finish()?.flush().map_err(|e| Error::io(path, e))
}
