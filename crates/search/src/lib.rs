//! Nearest-neighbour search, shared by liploc-retrieve and liploc-localize. Exact top-K:
//! a blocked matrix product (queries x database^T, sgemm per block) over all cores, with
//! a running top-K per query, so the Q x N score matrix never exists in memory. Ties are
//! broken by the lower database row, so results do not depend on blocking or thread
//! count.

use rayon::prelude::*;

mod index;
mod interface;
mod ivf;
mod kernel;
mod sequence;
pub use index::{ExactIndex, SearchParams};
pub use interface::{open_index, Database, Index, IndexKind, IndexSpec, SavedIndex};
pub use ivf::{IvfIndex, IvfParams, Measured, Probe, DEFAULT_TARGET, IVF_FORMAT};
pub use sequence::{drive_starts, search_sequence, SequenceRule};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Similarity {
    /// Dot product of L2-normalised vectors.
    Cosine,
    /// Raw dot product (the release's similarity).
    Dot,
}

liploc_core::named!(
    Similarity,
    "similarity",
    Cosine => "cosine": "dot product of L2-normalised vectors",
    Dot => "dot": "raw dot product (the release's similarity)",
);

/// Row-major [n, dim] matrix of vectors.
#[derive(Debug, Clone, Copy)]
pub struct Rows<'a> {
    pub data: &'a [f32],
    pub dim: usize,
}

impl Rows<'_> {
    pub fn len(&self) -> usize {
        self.data.len() / self.dim.max(1)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

pub fn l2_normalized(data: &[f32], dim: usize) -> Vec<f32> {
    let mut out = data.to_vec();
    l2_normalize(&mut out, dim);
    out
}

/// Each row of `data` scaled to unit length in place (zero rows stay zero).
pub fn l2_normalize(data: &mut [f32], dim: usize) {
    for row in data.chunks_exact_mut(dim) {
        let n = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        if n > 0.0 {
            row.iter_mut().for_each(|v| *v /= n);
        }
    }
}

/// The best `k` of a stream of (score, row) candidates. Candidates at or above the bar
/// are appended, and when twice `k` have gathered the best `k` are selected and the bar
/// raised to the worst of them: constant work per candidate, where a sorted list would
/// shift once per insertion (and rows in rising order, a drive approaching the query's
/// place, would insert every one). `sorted` gives them best first.
#[derive(Debug, Clone)]
struct RunningTopK {
    k: usize,
    items: Vec<(f32, u32)>,
    /// Every candidate below it is worse than `k` already held.
    bar: f32,
}

/// Best first: higher score, then lower row.
fn rank_order(a: &(f32, u32), b: &(f32, u32)) -> std::cmp::Ordering {
    b.0.total_cmp(&a.0).then(a.1.cmp(&b.1))
}

impl RunningTopK {
    fn new(k: usize) -> Self {
        Self {
            k,
            items: Vec::with_capacity(2 * k.max(8)),
            bar: if k == 0 {
                f32::INFINITY
            } else {
                f32::NEG_INFINITY
            },
        }
    }

    /// Push many candidates, those at or above `floor` only (a bar known in advance).
    fn push_all(&mut self, candidates: impl Iterator<Item = (f32, u32)>, floor: f32) {
        for (s, r) in candidates {
            if s >= floor {
                self.push(s, r);
            }
        }
    }

    /// Push `scores[j]` as row `first + j`, those at or above `floor` and for which
    /// `keep(row)` holds. Eight scores at a time are ruled out by their maximum (most
    /// are far below the bar), so the common case is a vectorised pass.
    fn push_scores(&mut self, scores: &[f32], first: u32, floor: f32, keep: impl Fn(u32) -> bool) {
        const LANES: usize = 8;
        for (c, chunk) in scores.chunks(LANES).enumerate() {
            let bar = self.bar.max(floor);
            let mut m = [f32::NEG_INFINITY; LANES];
            for (a, &b) in m.iter_mut().zip(chunk) {
                *a = if b > *a { b } else { *a };
            }
            if m.iter().all(|&v| v < bar) {
                continue;
            }
            for (j, &s) in chunk.iter().enumerate() {
                let row = first + (c * LANES + j) as u32;
                if s >= bar.max(self.bar) && keep(row) {
                    self.push(s, row);
                }
            }
        }
    }

    #[inline]
    fn push(&mut self, score: f32, row: u32) {
        if score < self.bar || self.k == 0 {
            return;
        }
        self.items.push((score, row));
        if self.items.len() >= 2 * self.k.max(8) {
            self.compact();
        }
    }

    /// Keep the best `k`, the bar at the worst of them.
    fn compact(&mut self) {
        if self.items.len() > self.k {
            self.items.select_nth_unstable_by(self.k - 1, rank_order);
            self.items.truncate(self.k);
            // After the selection the k-th is the worst kept: the others rank before it.
            self.bar = self.items[self.k - 1].0;
        }
    }

    /// The best `k`, best first.
    fn sorted(mut self) -> Vec<(f32, u32)> {
        self.compact();
        self.items.sort_by(rank_order);
        self.items
    }
}

/// Result of a search: for each query, `k` database rows and scores, best first.
#[derive(Debug, Clone, PartialEq)]
pub struct Neighbours {
    pub k: usize,
    pub index: Vec<i64>,
    pub score: Vec<f32>,
}

const QUERY_BLOCK: usize = 256;
const DB_BLOCK: usize = 1024;
/// Below this many queries in a block, one dot product per pair: a matrix product would
/// spend more on packing the database than on the products (a single query in a map).
const DIRECT_BELOW: usize = 4;

/// Dot product with eight running sums (so the compiler vectorises it).
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `scores[qb x db] = Q[qb x dim] * D[db x dim]^T` for row-major Q and D.
fn block_scores(q: &[f32], d: &[f32], dim: usize, qb: usize, db: usize, scores: &mut [f32]) {
    if qb < DIRECT_BELOW {
        for i in 0..qb {
            let qi = &q[i * dim..(i + 1) * dim];
            for (j, s) in scores[i * db..(i + 1) * db].iter_mut().enumerate() {
                *s = dot(qi, &d[j * dim..(j + 1) * dim]);
            }
        }
        return;
    }
    gemm_scores(q, d, dim, qb, db, scores);
}

/// [`block_scores`] by the matrix product alone. Each score is the same sum in the same
/// order whichever rows share the call, so a product split by rows equals one product.
fn gemm_scores(q: &[f32], d: &[f32], dim: usize, qb: usize, db: usize, scores: &mut [f32]) {
    // SAFETY: q holds at least qb*dim, d at least db*dim and scores at least qb*db
    // elements, row-major with the strides given; matrixmultiply reads and writes only
    // within them.
    unsafe {
        matrixmultiply::sgemm(
            qb,
            dim,
            db,
            1.0,
            q.as_ptr(),
            dim as isize,
            1,
            d.as_ptr(),
            1,
            dim as isize,
            0.0,
            scores.as_mut_ptr(),
            db as isize,
            1,
        );
    }
}

/// Exact search. `allowed` masks database rows (false = never returned, e.g. frames
/// without a pose); `exclude` gives, per query, a database row to skip (self-match).
pub fn search(
    queries: Rows,
    database: Rows,
    k: usize,
    similarity: Similarity,
    allowed: Option<&[bool]>,
    exclude: Option<&[Option<usize>]>,
) -> Neighbours {
    assert_eq!(queries.dim, database.dim, "dimensions differ");
    let dim = queries.dim;
    let (qn, dn);
    let (q, d) = match similarity {
        Similarity::Cosine => {
            qn = l2_normalized(queries.data, dim);
            dn = l2_normalized(database.data, dim);
            (qn.as_slice(), dn.as_slice())
        }
        Similarity::Dot => (queries.data, database.data),
    };
    let nq = queries.len();
    let nd = database.len();
    let query_blocks = nq.div_ceil(QUERY_BLOCK);
    // Fewer query blocks than threads (one image in a map): the database is split into
    // spans searched in parallel, and their top-Ks merged.
    let spans = if query_blocks >= rayon::current_num_threads() {
        1
    } else {
        rayon::current_num_threads()
            .min(nd.div_ceil(DB_BLOCK))
            .max(1)
    };
    let span_len = nd.div_ceil(spans).div_ceil(DB_BLOCK) * DB_BLOCK;
    let parts: Vec<Vec<RunningTopK>> = (0..query_blocks * spans)
        .into_par_iter()
        .map(|item| {
            let (b, span) = (item / spans, item % spans);
            let q0 = b * QUERY_BLOCK;
            let qb = QUERY_BLOCK.min(nq - q0);
            let mut tops = vec![RunningTopK::new(k); qb];
            let mut scores = vec![0f32; qb * DB_BLOCK];
            let end = nd.min((span + 1) * span_len);
            for d0 in (span * span_len..end).step_by(DB_BLOCK) {
                let db = DB_BLOCK.min(end - d0);
                block_scores(&q[q0 * dim..], &d[d0 * dim..], dim, qb, db, &mut scores);
                for (i, top) in tops.iter_mut().enumerate() {
                    let skip = exclude.and_then(|e| e[q0 + i]);
                    let row_scores = scores[i * db..(i + 1) * db].iter().enumerate();
                    let kept = row_scores
                        .map(|(j, &s)| (s, (d0 + j) as u32))
                        .filter(|&(_, r)| {
                            Some(r as usize) != skip && allowed.is_none_or(|a| a[r as usize])
                        });
                    top.push_all(kept, f32::NEG_INFINITY);
                }
            }
            tops
        })
        .collect();
    // Merge the spans of each query block (the order of rows is total, so the merge
    // gives what one pass would).
    let mut merged = Vec::with_capacity(nq);
    for block in parts.chunks(spans) {
        let mut tops = block[0].clone();
        for other in &block[1..] {
            for (top, o) in tops.iter_mut().zip(other) {
                for &(s, r) in &o.items {
                    top.push(s, r);
                }
            }
        }
        merged.extend(tops);
    }
    collect_neighbours(merged, k)
}

/// Each query's running top-K as index and score rows.
fn collect_neighbours(tops: impl IntoIterator<Item = RunningTopK>, k: usize) -> Neighbours {
    let mut index = Vec::new();
    let mut score = Vec::new();
    for top in tops {
        let items = top.sorted();
        for &(s, r) in &items {
            index.push(r as i64);
            score.push(s);
        }
        // Fewer candidates than k (only possible with masks): pad with -1 / -inf.
        for _ in items.len()..k {
            index.push(-1);
            score.push(f32::NEG_INFINITY);
        }
    }
    Neighbours { k, index, score }
}

/// The plain reference: one query at a time, every score, full sort. Used by the tests
/// and as the benchmark's baseline.
pub fn search_naive(queries: Rows, database: Rows, k: usize, similarity: Similarity) -> Neighbours {
    let dim = queries.dim;
    let (q, d) = match similarity {
        Similarity::Cosine => (
            l2_normalized(queries.data, dim),
            l2_normalized(database.data, dim),
        ),
        Similarity::Dot => (queries.data.to_vec(), database.data.to_vec()),
    };
    let mut index = Vec::new();
    let mut score = Vec::new();
    for qi in q.chunks_exact(dim) {
        let mut all: Vec<(f32, u32)> = d
            .chunks_exact(dim)
            .enumerate()
            .map(|(j, dj)| (qi.iter().zip(dj).map(|(a, b)| a * b).sum::<f32>(), j as u32))
            .collect();
        all.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        for &(s, j) in all.iter().take(k) {
            index.push(j as i64);
            score.push(s);
        }
    }
    Neighbours { k, index, score }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn similarities_are_named_once() {
        liploc_core::names::assert_names_round_trip::<Similarity>();
    }

    pub(crate) fn random(n: usize, dim: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..n * dim)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
            })
            .collect()
    }

    #[test]
    fn equals_brute_force_in_both_modes() {
        let (dim, nq, nd, k) = (24, 150, 5000, 25);
        let q = random(nq, dim, 1);
        let d = random(nd, dim, 2);
        for sim in [Similarity::Cosine, Similarity::Dot] {
            let fast = search(
                Rows { data: &q, dim },
                Rows { data: &d, dim },
                k,
                sim,
                None,
                None,
            );
            let slow = search_naive(Rows { data: &q, dim }, Rows { data: &d, dim }, k, sim);
            assert_eq!(fast.index, slow.index, "{sim:?}");
            for (a, b) in fast.score.iter().zip(&slow.score) {
                assert!((a - b).abs() < 1e-4, "{sim:?}: {a} vs {b}");
            }
            for row in fast.score.chunks_exact(k) {
                assert!(row.windows(2).all(|w| w[0] >= w[1]), "top-K not sorted");
            }
        }
    }

    #[test]
    fn a_few_queries_take_the_direct_path_with_the_same_result() {
        // 1 to 3 queries (below DIRECT_BELOW), a dimension that is no multiple of 8, a
        // database over several blocks; and QUERY_BLOCK + 1 queries: a full block and a single one.
        let (dim, nd, k) = (13, 4500, 7);
        let d = random(nd, dim, 3);
        for nq in [1, 2, 3, QUERY_BLOCK + 1] {
            let q = random(nq, dim, 4 + nq as u64);
            for sim in [Similarity::Cosine, Similarity::Dot] {
                let (qr, dr) = (Rows { data: &q, dim }, Rows { data: &d, dim });
                let fast = search(qr, dr, k, sim, None, None);
                let slow = search_naive(qr, dr, k, sim);
                assert_eq!(fast.index, slow.index, "{nq} queries, {sim:?}");
                for (a, b) in fast.score.iter().zip(&slow.score) {
                    assert!((a - b).abs() < 1e-5, "{a} vs {b}");
                }
            }
        }
        assert_eq!(
            dot(&[1.0; 13], &(0..13).map(|v| v as f32).collect::<Vec<_>>()),
            78.0
        );
    }

    #[test]
    fn k_zero_returns_nothing_instead_of_panicking() {
        let q = random(3, 4, 1);
        let d = random(5, 4, 2);
        let (qr, dr) = (Rows { data: &q, dim: 4 }, Rows { data: &d, dim: 4 });
        let nn = search(qr, dr, 0, Similarity::Cosine, None, None);
        assert_eq!((nn.k, nn.index.len(), nn.score.len()), (0, 0, 0));
    }

    #[test]
    fn ties_go_to_the_lower_row_and_masks_apply() {
        let dim = 2;
        // Database rows 0..6: rows 1, 3 and 4 are identical best matches for the query.
        let d = vec![0.0, 1.0, 1.0, 0.0, 0.5, 0.5, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0];
        let q = vec![1.0, 0.0];
        let r = search(
            Rows { data: &q, dim },
            Rows { data: &d, dim },
            3,
            Similarity::Dot,
            None,
            None,
        );
        assert_eq!(r.index, vec![1, 3, 4]);
        let allowed = [true, false, true, true, true, true];
        let r = search(
            Rows { data: &q, dim },
            Rows { data: &d, dim },
            3,
            Similarity::Dot,
            Some(&allowed),
            Some(&[Some(3)]),
        );
        assert_eq!(r.index, vec![4, 2, 0]);
        assert_eq!(r.score, vec![1.0, 0.5, 0.0]);
    }
}
