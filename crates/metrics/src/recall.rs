//! Recall@K at a distance threshold: the one implementation that liploc-evaluate reports
//! and liploc-train's validation uses.
//!
//! A query counts at K when any of its top K database frames lies within the threshold of
//! the query's position. Queries without a pose (NaN position) are skipped and counted;
//! database frames without a pose are never hits.

use serde::{Deserialize, Serialize};
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Distance {
    /// Ground-plane Euclidean distance on the dataset's two ground axes.
    Ground,
    /// The release's: translation components 2 and 3 (y and z), whatever the dataset.
    Release,
    /// Full 3-D Euclidean distance.
    #[serde(rename = "3d")]
    ThreeD,
}

liploc_core::named!(
    Distance,
    "distance",
    Ground => "ground": "ground-plane distance on the dataset's axes (KITTI camera x, z; KITTI-360 world x, y)",
    Release => "release": "the authors' code: translation components y and z",
    ThreeD => "3d": "full 3-D distance between the positions",
);

impl Distance {
    pub fn between(self, a: &[f64; 3], b: &[f64; 3], ground_axes: [usize; 2]) -> f64 {
        let axes: &[usize] = match self {
            Distance::Ground => &ground_axes,
            Distance::Release => &[1, 2],
            Distance::ThreeD => &[0, 1, 2],
        };
        axes.iter()
            .map(|&i| (a[i] - b[i]).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    pub fn describe(self, ground_axes: [usize; 2]) -> String {
        let n = ["x", "y", "z"];
        match self {
            Distance::Ground => format!(
                "ground plane ({}, {})",
                n[ground_axes[0]], n[ground_axes[1]]
            ),
            Distance::Release => "release (translation y, z)".into(),
            Distance::ThreeD => "3-D (x, y, z)".into(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recall {
    /// recall[k - 1] = recall@k, k = 1..=K.
    pub recall: Vec<f64>,
    pub queries_evaluated: usize,
    pub queries_without_pose: usize,
    pub database_frames: usize,
    /// Expected recall@k of a random ranking (same k), for comparison.
    pub chance: Vec<f64>,
    /// Posed queries with no database frame within the threshold: misses whatever the
    /// ranking (counted in `recall`, and left out of `recall_with_positive`).
    #[serde(default)]
    pub queries_without_positive: usize,
    /// Recall@k over the queries that have at least one database frame within the
    /// threshold.
    #[serde(default)]
    pub recall_with_positive: Vec<f64>,
}

/// Recall@1..=k. `topk[q]` lists database rows best first (-1 = none).
pub fn recall_at_k(
    query_positions: &[[f64; 3]],
    database_positions: &[[f64; 3]],
    topk: &[Vec<i64>],
    k: usize,
    threshold_m: f64,
    distance: Distance,
    ground_axes: [usize; 2],
) -> Recall {
    let posed_db: Vec<&[f64; 3]> = database_positions
        .iter()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .collect();
    let mut hits = vec![0usize; k];
    let mut evaluated = 0;
    let mut without = 0;
    let mut chance = vec![0.0; k];
    let mut without_positive = 0;
    for (q, pos) in query_positions.iter().enumerate() {
        if !pos.iter().all(|v| v.is_finite()) {
            without += 1;
            continue;
        }
        evaluated += 1;
        let first_hit = topk[q].iter().take(k).position(|&r| {
            r >= 0
                && distance.between(pos, &database_positions[r as usize], ground_axes)
                    <= threshold_m
        });
        if let Some(i) = first_hit {
            for h in &mut hits[i..] {
                *h += 1;
            }
        }
        // Random ranking: P(no correct in the first j) = prod_{i<j} (n - m - i) / (n - i).
        let n = posed_db.len();
        let m = posed_db
            .iter()
            .filter(|p| distance.between(pos, p, ground_axes) <= threshold_m)
            .count();
        without_positive += usize::from(m == 0);
        let mut p_miss = 1.0;
        for (j, c) in chance.iter_mut().enumerate() {
            if j < n {
                p_miss *= (n.saturating_sub(m + j)) as f64 / (n - j) as f64;
            }
            *c += 1.0 - p_miss;
        }
    }
    let e = evaluated.max(1) as f64;
    // Every hit is a query with a positive, so the hits divide by that count alone.
    let with_positive = (evaluated - without_positive).max(1) as f64;
    Recall {
        queries_without_positive: without_positive,
        recall_with_positive: hits.iter().map(|&h| h as f64 / with_positive).collect(),
        recall: hits.iter().map(|&h| h as f64 / e).collect(),
        queries_evaluated: evaluated,
        queries_without_pose: without,
        database_frames: posed_db.len(),
        chance: chance.iter().map(|c| c / e).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances_are_named_once() {
        liploc_core::names::assert_names_round_trip::<Distance>();
    }

    #[test]
    fn recall_by_hand_in_each_distance_mode() {
        // KITTI-like camera frame: x lateral, y height, z forward; ground axes (0, 2).
        let db = [
            [0.0, 0.0, 0.0],
            [0.0, 0.0, 30.0],
            [15.0, 0.0, 0.0],
            [0.0, 25.0, 0.0],
            [f64::NAN; 3],
        ];
        let queries = [
            [0.0, 0.0, 1.0],
            [0.0, 0.0, 28.0],
            [14.0, 0.0, 12.0],
            [f64::NAN; 3],
        ];
        let topk = vec![vec![1, 0, 2], vec![0, 2, 1], vec![3, 1, 0], vec![0, 1, 2]];
        // Ground (x, z): q0 -> db1 is 29 m (miss), db0 1 m (hit at 2). q1 -> db0 28 m, db2 ~31.9 m,
        // db1 2 m (hit at 3). q2 -> db3: (14, 12) 18.4 m (hit at 1).
        let r = recall_at_k(&queries, &db, &topk, 3, 20.0, Distance::Ground, [0, 2]);
        assert_eq!(r.queries_evaluated, 3);
        assert_eq!(r.queries_without_pose, 1);
        assert_eq!(r.database_frames, 4);
        assert_eq!(r.recall, vec![1.0 / 3.0, 2.0 / 3.0, 1.0]);
        assert_eq!(r.queries_without_positive, 0);
        assert_eq!(r.recall_with_positive, r.recall);
        // Release (y, z): db3 is 25 m up -> q2 to db3 = sqrt(25^2 + 12^2) = 27.7 (miss); db1: 18 m (hit at 2).
        let r = recall_at_k(&queries, &db, &topk, 3, 20.0, Distance::Release, [0, 2]);
        assert_eq!(r.recall, vec![0.0, 2.0 / 3.0, 1.0]);
        // 3-D: q2 -> db3 = sqrt(14^2 + 25^2 + 12^2) = 31.1 (miss), db1 = sqrt(14^2 + 18^2) = 22.8 (miss),
        // db0 = sqrt(14^2 + 12^2) = 18.4 (hit at 3); q0 and q1 are on the axis, as on the ground.
        let r = recall_at_k(&queries, &db, &topk, 3, 20.0, Distance::ThreeD, [0, 2]);
        assert_eq!(r.recall, vec![0.0, 1.0 / 3.0, 1.0]);
    }

    #[test]
    fn chance_by_hand() {
        // One query, 4 database frames, 1 within the threshold: chance@1 = 1/4, @2 = 1/2.
        let db = [
            [0.0; 3],
            [100.0, 0.0, 0.0],
            [200.0, 0.0, 0.0],
            [300.0, 0.0, 0.0],
        ];
        let r = recall_at_k(
            &[[1.0, 0.0, 0.0]],
            &db,
            &[vec![1, 2]],
            2,
            20.0,
            Distance::ThreeD,
            [0, 1],
        );
        assert!((r.chance[0] - 0.25).abs() < 1e-12 && (r.chance[1] - 0.5).abs() < 1e-12);
        assert_eq!(r.recall, vec![0.0, 0.0]);
        // A second query 150 m from every database frame has no positive: it counts as a
        // miss in recall and is left out of recall_with_positive. The first query's top 2
        // (rows 0, 1) hold its positive at rank 1.
        let r = recall_at_k(
            &[[1.0, 0.0, 0.0], [150.0, 0.0, 0.0]],
            &db,
            &[vec![0, 1], vec![1, 2]],
            2,
            20.0,
            Distance::ThreeD,
            [0, 1],
        );
        assert_eq!(r.queries_without_positive, 1);
        assert_eq!(r.recall, vec![0.5, 0.5]);
        assert_eq!(r.recall_with_positive, vec![1.0, 1.0]);
    }
}
