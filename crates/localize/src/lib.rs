//! liploc-localize as a library: camera images placed in a LiDAR map (`liploc.map/1`).
//!
//! Each query image is brought to the checkpoint's frames camera size by the rule its
//! frames were made with ([`CameraPrep`], the whole image stretched, nothing cropped),
//! embedded by the checkpoint's camera encoder with its own input transforms, and
//! searched in the map (cosine by default, optionally fused over a sequence of queries,
//! liploc-search's rule). The estimate of a query is the pose of its best map entry.
//! [`output`] writes the results: `poses.jsonl`, `localization.mcap`, `localization.json`.

pub mod output;
mod queries;

pub use queries::{
    embed_frames, embed_images, image_files, read_image, CameraPrep, Queries, Query, QuerySource,
    IMAGE_PERIOD_NS,
};

use liploc_checkpoint::Checkpoint;
use liploc_core::map::Map;
use liploc_core::pose::Pose;
use liploc_core::{Error, Result};
use liploc_search::{drive_starts, search_sequence, Rows, SequenceRule, Similarity};
use std::path::Path;

/// Refuse a map that was not made by this checkpoint's weights, or whose embeddings do
/// not have the checkpoint's dimension.
pub fn check_map<B: burn::tensor::backend::Backend>(
    ck: &Checkpoint<B>,
    checkpoint_path: &Path,
    weights: &str,
    map: &Map,
    map_path: &Path,
) -> Result<()> {
    if map.checkpoint_hash != ck.weights_hash {
        return Err(Error::Usage(format!(
            "{} was built with other weights (blake3 {}) than {} (blake3 {}); \
             build the map with this checkpoint (liploc-embed map) or pass the checkpoint it was built with",
            map_path.display(),
            short(&map.checkpoint_hash),
            checkpoint_path.join(weights).display(),
            short(&ck.weights_hash),
        )));
    }
    let dim = ck.config.train.model.projection_dim;
    if map.dim != dim {
        return Err(Error::invalid(
            map_path,
            format!("{}-d entries, the checkpoint embeds in {dim}-d", map.dim),
        ));
    }
    if map.poses.iter().all(Option::is_none) {
        return Err(Error::invalid(
            map_path,
            "no map entry has a pose: nothing to place a query at",
        ));
    }
    Ok(())
}

fn short(hash: &str) -> &str {
    &hash[..hash.len().min(12)]
}

/// One map entry a query matched.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// Row of the map.
    pub entry: usize,
    pub score: f32,
}

/// How the map is searched.
#[derive(Debug, Clone)]
pub struct SearchParams {
    pub k: usize,
    pub similarity: Similarity,
    pub sequence_length: usize,
    pub sequence_speeds: Vec<f32>,
}

/// The top-`k` map entries of each query (queries in order, one drive; fusion follows
/// each mapping drive separately). Entries without a pose are never returned.
pub fn search_map(map: &Map, queries: &[f32], params: &SearchParams) -> Vec<Vec<Candidate>> {
    let allowed: Vec<bool> = map.poses.iter().map(Option::is_some).collect();
    let starts = drive_starts(&map.drive_of);
    let rule = SequenceRule {
        length: params.sequence_length,
        speeds: &params.sequence_speeds,
        drive_start: Some(&starts),
    };
    let n = search_sequence(
        Rows {
            data: queries,
            dim: map.dim,
        },
        Rows {
            data: &map.vectors,
            dim: map.dim,
        },
        params.k,
        params.similarity,
        rule,
        Some(&allowed),
        None,
    );
    n.index
        .chunks(n.k.max(1))
        .zip(n.score.chunks(n.k.max(1)))
        .map(|(rows, scores)| {
            rows.iter()
                .zip(scores)
                .filter(|(&r, _)| r >= 0)
                .map(|(&r, &score)| Candidate {
                    entry: r as usize,
                    score,
                })
                .collect()
        })
        .take(queries.len() / map.dim.max(1))
        .collect()
}

/// The estimated pose of a query: its best candidate's (every candidate has one).
pub fn estimate(map: &Map, candidates: &[Candidate]) -> Option<Pose> {
    candidates.first().and_then(|c| map.poses[c.entry])
}
