//! Sequence fusion: query i is matched against map entry j by the mean similarity of the
//! `L` pairs along a path ending there,
//!
//! ```text
//! fused(i, j) = max over speeds v of  mean over t = 0..L-1 of sim(query[i - t], map[j - round(v t)]),
//! ```
//!
//! queries and map each in frame order of one drive; `v` is map frames per query frame
//! (`[1.0]`, the default, is SeqSLAM's fixed diagonal: the same speed along both; a few
//! speeds is its velocity search, for a query drive faster or slower than the map's).
//! Terms that would fall before the first query, or before the first frame of map entry
//! j's own drive, are left out: a path never crosses from one mapping drive into another.
//! A short sequence of frames is far less ambiguous than one. `L = 1` is the
//! single-frame search itself ([`crate::search`]), exactly.

use crate::{l2_normalized, search, Neighbours, Rows, RunningTopK, Similarity};
use rayon::prelude::*;
use std::borrow::Cow;

/// How a sequence of queries is matched along the map (see the module).
#[derive(Debug, Clone, Copy)]
pub struct SequenceRule<'a> {
    /// Frames fused, `L`; 1 is the single-frame search.
    pub length: usize,
    /// Map frames per query frame along the path; the best speed counts.
    pub speeds: &'a [f32],
    /// Per map row, the row its drive begins at (a map of several drives); `None`: one
    /// drive.
    pub drive_start: Option<&'a [usize]>,
}

impl SequenceRule<'_> {
    /// SeqSLAM's fixed diagonal over one drive.
    pub fn diagonal(length: usize) -> SequenceRule<'static> {
        SequenceRule {
            length,
            speeds: &[1.0],
            drive_start: None,
        }
    }
}

/// Per map row, the row its drive begins at, from each row's drive number (rows of one
/// drive contiguous).
pub fn drive_starts(drive_of: &[usize]) -> Vec<usize> {
    let mut start = 0;
    (0..drive_of.len())
        .map(|j| {
            if j > 0 && drive_of[j] != drive_of[j - 1] {
                start = j;
            }
            start
        })
        .collect()
}

/// `Q M^T` [nq x nm], blocks of query rows on all cores.
fn similarity_matrix(q: &[f32], m: &[f32], dim: usize, nq: usize, nm: usize) -> Vec<f32> {
    let mut sim = vec![0f32; nq * nm];
    if nq == 0 || nm == 0 {
        return sim;
    }
    if nq < crate::DIRECT_BELOW {
        crate::block_scores(q, m, dim, nq, nm, &mut sim);
        return sim;
    }
    sim.par_chunks_mut(ROW_BLOCK * nm)
        .enumerate()
        .for_each(|(b, rows)| {
            let q0 = b * ROW_BLOCK;
            crate::gemm_scores(&q[q0 * dim..], m, dim, rows.len() / nm, nm, rows);
        });
    sim
}

/// Query rows per block of the similarity matrix.
const ROW_BLOCK: usize = 32;

/// Top-`k` map rows per query under sequence fusion by `rule` (see the module).
/// `allowed` masks map rows (e.g. without a pose), `exclude` one row per query.
pub fn search_sequence(
    queries: Rows,
    map: Rows,
    k: usize,
    similarity: Similarity,
    rule: SequenceRule,
    allowed: Option<&[bool]>,
    exclude: Option<&[Option<usize>]>,
) -> Neighbours {
    let length = rule.length;
    if length <= 1 {
        return search(queries, map, k, similarity, allowed, exclude);
    }
    assert!(!rule.speeds.is_empty(), "at least one speed");
    if let Some(s) = rule.drive_start {
        assert_eq!(s.len(), map.len(), "one drive start per map row");
    }
    assert_eq!(queries.dim, map.dim, "dimensions differ");
    let dim = queries.dim;
    // Borrowed as given for dot (a map is large: no copy), normalised copies for cosine.
    let (q, m): (Cow<[f32]>, Cow<[f32]>) = match similarity {
        Similarity::Cosine => (
            l2_normalized(queries.data, dim).into(),
            l2_normalized(map.data, dim).into(),
        ),
        Similarity::Dot => (queries.data.into(), map.data.into()),
    };
    let (nq, nm) = (queries.len(), map.len());
    // The whole similarity matrix: fusion reads along its diagonals.
    let sim = similarity_matrix(&q, &m, dim, nq, nm);
    let tops: Vec<RunningTopK> = (0..nq)
        .into_par_iter()
        .map(|i| {
            let mut top = RunningTopK::new(k);
            let skip = exclude.and_then(|e| e[i]);
            for j in 0..nm {
                if Some(j) == skip || allowed.is_some_and(|a| !a[j]) {
                    continue;
                }
                let first = rule.drive_start.map_or(0, |s| s[j]);
                let mut best = f32::NEG_INFINITY;
                for &v in rule.speeds {
                    let (mut sum, mut terms) = (0f32, 0usize);
                    for t in 0..length.min(i + 1) {
                        let back = (v * t as f32).round() as usize;
                        if back > j - first {
                            break;
                        }
                        sum += sim[(i - t) * nm + (j - back)];
                        terms += 1;
                    }
                    best = best.max(sum / terms as f32);
                }
                top.push(best, j as u32);
            }
            top
        })
        .collect();
    crate::collect_neighbours(tops, k)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_threaded_similarity_matrix_is_the_one_product_bit_for_bit() {
        // 150 query rows: four full row blocks and a remainder of 22; a 256-wide space.
        let (nq, nm, dim) = (150, 97, 256);
        let val = |i: usize| ((i * 7919) % 1013) as f32 / 1013.0 - 0.5;
        let q: Vec<f32> = (0..nq * dim).map(val).collect();
        let m: Vec<f32> = (0..nm * dim).map(|i| val(i + 5)).collect();
        let mut one = vec![0f32; nq * nm];
        crate::gemm_scores(&q, &m, dim, nq, nm, &mut one);
        let threaded = similarity_matrix(&q, &m, dim, nq, nm);
        assert!(threaded
            .iter()
            .zip(&one)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
        // And it is the product: one entry by hand.
        let want: f64 = (0..dim)
            .map(|t| q[3 * dim + t] as f64 * m[5 * dim + t] as f64)
            .sum();
        assert!((threaded[3 * nm + 5] as f64 - want).abs() < 1e-4);
    }

    /// Direct transcription of the rule, one pair at a time in f64.
    fn fused_reference(
        q: &[f32],
        m: &[f32],
        dim: usize,
        length: usize,
        speeds: &[f64],
        drive_of: &[usize],
    ) -> Vec<Vec<f64>> {
        let cos = |a: &[f32], b: &[f32]| {
            let d: f64 = a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum();
            let n = |v: &[f32]| v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
            d / (n(a) * n(b))
        };
        let (nq, nm) = (q.len() / dim, m.len() / dim);
        (0..nq)
            .map(|i| {
                (0..nm)
                    .map(|j| {
                        let mut best = f64::NEG_INFINITY;
                        for v in speeds {
                            let mut terms = Vec::new();
                            for t in 0..length {
                                let back = (v * t as f64).round() as i64;
                                let r = j as i64 - back;
                                // Inside the query drive and inside map entry j's drive.
                                if t <= i && r >= 0 && drive_of[r as usize] == drive_of[j] {
                                    let r = r as usize;
                                    terms.push(cos(
                                        &q[(i - t) * dim..(i - t + 1) * dim],
                                        &m[r * dim..(r + 1) * dim],
                                    ));
                                }
                            }
                            best = best.max(terms.iter().sum::<f64>() / terms.len() as f64);
                        }
                        best
                    })
                    .collect()
            })
            .collect()
    }

    fn lcg(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 33) as f32 / (1u64 << 31) as f32) - 0.5
            })
            .collect()
    }

    #[test]
    fn equals_the_rule_and_length_one_is_the_single_frame_search() {
        let dim = 6;
        let (q, m) = (lcg(12 * dim, 1), lcg(30 * dim, 2));
        let (qr, mr) = (Rows { data: &q, dim }, Rows { data: &m, dim });
        assert_eq!(
            search_sequence(
                qr,
                mr,
                5,
                Similarity::Cosine,
                SequenceRule::diagonal(1),
                None,
                None
            ),
            search(qr, mr, 5, Similarity::Cosine, None, None)
        );
        // One drive on the diagonal; three drives (rows 0-9, 10-21, 22-29) with speeds.
        let one_drive = vec![0; 30];
        let three: Vec<usize> = (0..30)
            .map(|j| (j >= 10) as usize + (j >= 22) as usize)
            .collect();
        let starts = drive_starts(&three);
        assert_eq!((starts[9], starts[10], starts[29]), (0, 10, 22));
        let cases: [(&[f32], &[usize], bool); 3] = [
            (&[1.0], &one_drive, false),
            (&[1.0], &three, true),
            (&[0.5, 1.0, 1.5, 2.0], &three, true),
        ];
        for (speeds, drive_of, split) in cases {
            for length in [2, 3, 7] {
                let rule = SequenceRule {
                    length,
                    speeds,
                    drive_start: split.then_some(&starts[..]),
                };
                let got = search_sequence(qr, mr, 4, Similarity::Cosine, rule, None, None);
                let v: Vec<f64> = speeds.iter().map(|&v| v as f64).collect();
                let want = fused_reference(&q, &m, dim, length, &v, drive_of);
                for (i, row) in want.iter().enumerate() {
                    let mut order: Vec<usize> = (0..30).collect();
                    order.sort_by(|&a, &b| row[b].total_cmp(&row[a]).then(a.cmp(&b)));
                    assert_eq!(
                        &got.index[i * 4..i * 4 + 4],
                        &order[..4].iter().map(|&r| r as i64).collect::<Vec<_>>()[..],
                        "L {length} speeds {speeds:?} query {i}"
                    );
                    assert!((got.score[i * 4] as f64 - row[order[0]]).abs() < 1e-5);
                }
            }
        }
    }

    #[test]
    fn a_faster_query_drive_is_found_at_its_speed() {
        // The map passes places 0..16 one per frame; the query drive passes every second
        // place (twice the speed): 6, 8, 10, where places 10 and 3 look alike.
        let place = |p: usize| -> Vec<f32> {
            let mut v = vec![0.0; 16];
            v[if p == 10 { 3 } else { p }] = 1.0;
            v
        };
        let m: Vec<f32> = (0..16).flat_map(place).collect();
        let q: Vec<f32> = [6, 8, 10].into_iter().flat_map(place).collect();
        let (qr, mr) = (Rows { data: &q, dim: 16 }, Rows { data: &m, dim: 16 });
        let rule = |speeds| SequenceRule {
            length: 3,
            speeds,
            drive_start: None,
        };
        let same = search_sequence(qr, mr, 1, Similarity::Cosine, rule(&[1.0]), None, None);
        assert_eq!(same.index[2], 3, "on the diagonal the look-alike wins");
        let two = search_sequence(qr, mr, 1, Similarity::Cosine, rule(&[1.0, 2.0]), None, None);
        assert_eq!(two.index[2], 10);
        assert!((two.score[2] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn a_sequence_resolves_what_one_frame_cannot() {
        // The map: a drive of 8 places; places 2 and 6 look alike. The query drive
        // passes places 4, 5, 6: its last frame alone matches 2 as well as 6 (and 2 comes
        // first), the sequence of three only 6.
        let place = |p: usize| -> Vec<f32> {
            let mut v = vec![0.0; 8];
            v[if p == 6 { 2 } else { p }] = 1.0;
            v
        };
        let m: Vec<f32> = (0..8).flat_map(place).collect();
        let q: Vec<f32> = [4, 5, 6].into_iter().flat_map(place).collect();
        let (qr, mr) = (Rows { data: &q, dim: 8 }, Rows { data: &m, dim: 8 });
        let rule = SequenceRule::diagonal;
        let one = search_sequence(qr, mr, 1, Similarity::Cosine, rule(1), None, None);
        assert_eq!(one.index[2], 2);
        let three = search_sequence(qr, mr, 1, Similarity::Cosine, rule(3), None, None);
        assert_eq!(three.index[2], 6);
        // Masked rows are never returned.
        let allowed: Vec<bool> = (0..8).map(|j| j != 6).collect();
        let masked = search_sequence(qr, mr, 1, Similarity::Cosine, rule(3), Some(&allowed), None);
        assert_ne!(masked.index[2], 6);
    }
}
