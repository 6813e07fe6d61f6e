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
    bag_camera_topic, camera_input, embed_bag, embed_frames, embed_images, image_files, read_image,
    CameraPrep, Queries, Query, QuerySource, IMAGE_PERIOD_NS,
};

use liploc_checkpoint::Checkpoint;
use liploc_core::map::Map;
use liploc_core::pose::Pose;
use liploc_core::{Error, Result};
pub use liploc_search::SearchParams;
use liploc_search::{open_index, Database, Index, IndexSpec, Measured, Probe, Rows, Similarity};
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

/// A map made ready for many searches through liploc-search's one interface (an exact
/// index over its vectors, fusing along each mapping drive, or a saved IVF index of
/// them), returning only entries with a pose.
pub struct MapIndex<'a> {
    pub map: &'a Map,
    index: Box<dyn Index>,
}

impl<'a> MapIndex<'a> {
    /// The index `spec` names over `map` (for searches of the top `k`); `vectors()` gives
    /// the map's vectors when the index needs them (a saved IVF index does not: the map
    /// may be read without them). An IVF index built here chooses its settings on
    /// `queries` ([`Probe`]; None, or too few to measure on: the map's own entries).
    pub fn open(
        map: &'a Map,
        spec: &IndexSpec,
        k: usize,
        queries: Option<&[f32]>,
        vectors: impl FnOnce() -> Result<Vec<f32>>,
        log: impl Fn(&str),
    ) -> Result<Self> {
        let database = Database {
            dim: map.dim,
            allowed: Some(map.poses.iter().map(Option::is_some).collect()),
            drive_of: Some(&map.drive_of),
        };
        let probe = Probe {
            k,
            queries: queries.map(|q| {
                let rows = Rows {
                    data: q,
                    dim: map.dim,
                };
                (rows, None)
            }),
        };
        let index = open_index(spec, database, probe, vectors, log)?;
        Ok(MapIndex { map, index })
    }

    /// What an approximate index measured of itself.
    pub fn measured(&self) -> Option<&Measured> {
        self.index.measured()
    }

    /// An exact index over `map` (read with its vectors).
    pub fn new(map: &'a Map, similarity: Similarity) -> Self {
        let spec = IndexSpec::exact(similarity);
        Self::open(map, &spec, 1, None, || Ok(map.vectors.clone()), |_| {})
            .expect("an exact index opens from the map's vectors")
    }

    /// The top-`k` map entries of each query (queries in order, one drive; fusion
    /// follows each mapping drive separately). Entries without a pose are never
    /// returned.
    pub fn search(&self, queries: &[f32], params: &SearchParams) -> Vec<Vec<Candidate>> {
        let queries = Rows {
            data: queries,
            dim: self.map.dim,
        };
        let n = self.index.search(queries, params, None);
        let k = n.k.max(1);
        n.index
            .chunks(k)
            .zip(n.score.chunks(k))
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
            .collect()
    }
}

/// The estimated pose of a query: its best candidate's (every candidate has one).
pub fn estimate(map: &Map, candidates: &[Candidate]) -> Option<Pose> {
    candidates.first().and_then(|c| map.poses[c.entry])
}

#[cfg(test)]
mod tests {
    use super::*;
    use liploc_core::map::MapDrive;
    use liploc_core::provenance::Provenance;

    fn map(vectors: Vec<f32>, dim: usize, drive_of: Vec<usize>, posed: &[bool]) -> Map {
        let n = drive_of.len();
        Map {
            dim,
            vectors,
            frames: (0..n as i64).collect(),
            drive_of,
            poses: posed
                .iter()
                .enumerate()
                .map(|(i, &p)| {
                    p.then(|| {
                        Pose::from_translation_quaternion(
                            [i as f64, 0.0, 0.0],
                            [0.0, 0.0, 0.0, 1.0],
                        )
                    })
                })
                .collect(),
            drives: vec![
                MapDrive {
                    dataset: "t".into(),
                    sequence: "a".into(),
                    frames_blake3: String::new(),
                };
                2
            ],
            checkpoint_hash: String::new(),
            model: serde_json::Value::Null,
            normalized: false,
            ground_axes: [0, 1],
            provenance: Provenance::new("t", "0", serde_json::json!({})),
        }
    }

    #[test]
    fn the_prepared_index_ranks_as_the_plain_cosine_search_and_skips_unposed_entries() {
        let dim = 3;
        let vectors: Vec<f32> = (0..8 * dim).map(|v| ((v * 7 % 11) as f32) - 4.0).collect();
        let posed = [true, true, false, true, true, true, true, true];
        let m = map(vectors.clone(), dim, vec![0; 8], &posed);
        let queries = vec![1.0, -2.0, 0.5, 3.0, 3.0, -1.0];
        let params = SearchParams::top(3);
        let got = MapIndex::new(&m, Similarity::Cosine).search(&queries, &params);
        let allowed: Vec<bool> = posed.to_vec();
        let want = liploc_search::search(
            Rows {
                data: &queries,
                dim,
            },
            Rows {
                data: &vectors,
                dim,
            },
            3,
            Similarity::Cosine,
            Some(&allowed),
            None,
        );
        for (q, c) in got.iter().enumerate() {
            let rows: Vec<i64> = c.iter().map(|c| c.entry as i64).collect();
            assert_eq!(rows, want.index[q * 3..q * 3 + 3]);
            assert!(c.iter().all(|c| c.entry != 2));
            for (c, w) in c.iter().zip(&want.score[q * 3..q * 3 + 3]) {
                assert!((c.score - w).abs() < 1e-6);
            }
        }
        // Fewer posed entries than k: only those come back.
        let sparse = map(
            vectors,
            dim,
            vec![0; 8],
            &[false, false, false, true, false, false, false, false],
        );
        let got = MapIndex::new(&sparse, Similarity::Dot).search(&queries, &params);
        assert!(got.iter().all(|c| c.len() == 1 && c[0].entry == 3));
        assert_eq!(
            estimate(&sparse, &got[0]).unwrap().translation(),
            [3.0, 0.0, 0.0]
        );
    }

    #[test]
    fn sequence_paths_stay_inside_one_mapping_drive() {
        // Rows 0-2 are drive 0, rows 3-5 drive 1; the queries see e0 then e1. Row 3
        // matches the second query; the row before it (row 2, drive 0) does not match the
        // first. Inside its own drive row 3's path has no earlier frame, so it is scored
        // by its own frame alone (1.0); in a map where rows 2 and 3 were one drive it
        // would borrow row 2: (1 + 0) / 2.
        let e = |i: usize| -> Vec<f32> {
            let mut v = vec![0.0; 2];
            v[i] = 1.0;
            v
        };
        let vectors: Vec<f32> = [e(1), e(0), e(1), e(1), e(1), e(0)].concat();
        let queries = [e(0), e(1)].concat();
        let params = SearchParams {
            sequence_length: 2,
            sequence_speeds: vec![1.0],
            ..SearchParams::top(6)
        };
        let score_of_row_3 = |drive_of: Vec<usize>| {
            let m = map(vectors.clone(), 2, drive_of, &[true; 6]);
            let got = MapIndex::new(&m, Similarity::Cosine).search(&queries, &params);
            got[1].iter().find(|c| c.entry == 3).unwrap().score
        };
        assert!((score_of_row_3(vec![0, 0, 0, 1, 1, 1]) - 1.0).abs() < 1e-6);
        assert!((score_of_row_3(vec![0; 6]) - 0.5).abs() < 1e-6);
    }
}
