//! Approximate cosine search by an inverted file (IVF), the way faiss's `IndexIVFFlat`
//! shapes it: spherical k-means cuts the database into `nlist` cells; each cell's vectors
//! lie together, and a query scans only the `nprobe` cells whose centres are nearest.
//! Cells are scanned in the database's `reduce` principal directions (embeddings hold
//! nearly all their variance in a few dozen: a trained map 99.6 % in 64 of 256), and the
//! best few candidates of each query are then ranked again by the full vectors.
//!
//! Why this and not a graph: a batch of queries is searched cell by cell, each cell read
//! once for all the queries that probe it by a kernel that keeps one vector's running sum
//! in each register lane, so the work runs at the speed of a matrix product instead of
//! one pointer chase per visited node; a single query (an image placed in a map) scans
//! `nprobe` contiguous runs of memory. Without the reduction and with `nprobe = nlist` it
//! is the exact search. The index is written as `liploc.ivf/1` ([`file`]) and read back
//! memory-mapped, so a large map's index opens at once and costs the pages searches touch.
//!
//! The reduction, the candidates ranked again and the cells probed are not guesses: at
//! build time the index searches a sample of queries (or of its own entries) both exactly
//! and through itself, chooses the cheapest setting whose top-1 agreement with the exact
//! search meets a target, and records the agreement it measured ([`tune`]).

mod file;
mod train;
mod tune;
pub use tune::{Measured, Probe};

use crate::kernel::{LANES, QUERY_TILE};
use crate::{l2_normalized, rank_order, search, Neighbours, Rows, RunningTopK, Similarity};
use liploc_core::format::FormatTag;
use liploc_core::rng::Rng;
use liploc_core::tensorfile::TensorFile;
use rayon::prelude::*;
use std::collections::HashMap;
use std::ops::Range;
use std::sync::Arc;

/// Cells scanned per query by an index saved before indexes chose their own (such a file
/// records no choice).
const DEFAULT_NPROBE: usize = 128;

/// The top-1 agreement with exact search an index is tuned to unless told.
pub const DEFAULT_TARGET: f64 = 0.99;

/// Candidates beyond k ranked again by an index saved before indexes chose their own.
const DEFAULT_RERANK: usize = 8;

pub const IVF_FORMAT: FormatTag = FormatTag::new("liploc.ivf", 1);

/// How an IVF index is built.
#[derive(Debug, Clone, PartialEq)]
pub struct IvfParams {
    /// Cells (0: about 4 sqrt(n), faiss's rule of thumb).
    pub nlist: usize,
    /// Principal directions the cells are scanned in (0, or not below the dimension: the
    /// full vectors, no second ranking); None: chosen for the target.
    pub reduce: Option<usize>,
    /// Candidates beyond k a reduced scan keeps for the second ranking; None: chosen.
    pub rerank: Option<usize>,
    /// Cells a query scans unless a search says otherwise; None: chosen.
    pub nprobe: Option<usize>,
    /// The top-1 agreement with exact search the choices aim at.
    pub target: f64,
    /// Training points per cell for k-means (a sample; faiss uses 256).
    pub train_per_list: usize,
    pub iterations: usize,
    pub seed: u64,
    /// Store the vectors as half floats (half the memory, see docs/results/scale.md).
    pub half: bool,
}

impl Default for IvfParams {
    fn default() -> Self {
        IvfParams {
            nlist: 0,
            reduce: None,
            rerank: None,
            nprobe: None,
            target: DEFAULT_TARGET,
            train_per_list: 64,
            iterations: 10,
            seed: 42,
            half: false,
        }
    }
}

impl IvfParams {
    /// The cells for `n` vectors: as given, else about 4 sqrt(n); never more than `n`.
    pub fn lists_for(&self, n: usize) -> usize {
        let auto = (4.0 * (n as f64).sqrt()).round() as usize;
        (if self.nlist == 0 { auto } else { self.nlist }).clamp(1, n.max(1))
    }

    /// The parameters as a saved index records them.
    pub fn describe(&self) -> String {
        let nlist = match self.nlist {
            0 => "auto".to_string(),
            n => n.to_string(),
        };
        let given = |v: Option<usize>| v.map_or("chosen".to_string(), |v| v.to_string());
        format!(
            "nlist {nlist}, reduce {}, rerank {}, nprobe {}, target {}, {} training points per cell, {} iterations, seed {}, {} vectors",
            given(self.reduce),
            given(self.rerank),
            given(self.nprobe),
            self.target,
            self.train_per_list,
            self.iterations,
            self.seed,
            if self.half { "f16" } else { "f32" }
        )
    }
}

/// Vectors of the index: owned, or read in place from an index file.
enum Store {
    F32(Vec<f32>),
    F16(Vec<u16>),
    Mapped {
        file: Arc<TensorFile>,
        span: Range<usize>,
        half: bool,
    },
}

impl Store {
    fn new(values: Vec<f32>, half: bool) -> Self {
        if half {
            Store::F16(
                values
                    .iter()
                    .map(|&v| half::f16::from_f32(v).to_bits())
                    .collect(),
            )
        } else {
            Store::F32(values)
        }
    }

    fn is_half(&self) -> bool {
        matches!(self, Store::F16(_) | Store::Mapped { half: true, .. })
    }

    /// Values `span` as f32: in place, or converted from half floats into `scratch`.
    fn get<'a>(&'a self, span: Range<usize>, scratch: &'a mut Vec<f32>) -> &'a [f32] {
        let bits: &[u16] = match self {
            Store::F32(v) => return &v[span],
            Store::Mapped {
                file,
                span: s,
                half: false,
            } => return &file.f32_at(s)[span],
            Store::F16(v) => &v[span],
            Store::Mapped {
                file,
                span: s,
                half: true,
            } => &file.u16_at(s)[span],
        };
        scratch.clear();
        scratch.extend(bits.iter().map(|&b| half::f16::from_bits(b).to_f32()));
        scratch
    }

    fn len(&self) -> usize {
        match self {
            Store::F32(v) => v.len(),
            Store::F16(v) => v.len(),
            Store::Mapped { span, half, .. } => span.len() / if *half { 2 } else { 4 },
        }
    }
}

pub struct IvfIndex {
    dim: usize,
    /// Unit-length cell centres [nlist x dim].
    centroids: Vec<f32>,
    /// The principal directions scanned in [reduced x dim]; empty: the full vectors.
    directions: Vec<f32>,
    /// The centres in the scanned space [nlist x scan_dim].
    scan_centroids: Vec<f32>,
    /// Cell `c` holds entries `offsets[c]..offsets[c + 1]`.
    offsets: Vec<usize>,
    /// Cell `c`'s scanned vectors are blocks `block_start[c]..block_start[c + 1]` of
    /// `blocks`, each [`LANES`] vectors laid out for the scan kernel (see
    /// [`crate::kernel`]).
    block_start: Vec<usize>,
    /// The database row of each entry.
    rows: Vec<u32>,
    blocks: Store,
    /// With a reduction: the full unit vectors of the entries [n x dim], for the second
    /// ranking.
    full: Option<Store>,
    /// Rows of the database the index was built from (masked rows included).
    database_len: usize,
    /// Candidates beyond k a reduced scan keeps for the second ranking.
    rerank: usize,
    /// Cells a search scans unless told.
    nprobe: usize,
    /// What the index measured of itself when built (None: a file saved before indexes
    /// measured themselves).
    measured: Option<Measured>,
    /// The header metadata of the file it was read from (empty when built here).
    pub metadata: HashMap<String, String>,
}

/// What building an index learns before it lays out its cells: the entries (unit
/// length) in cell order, the cells, and the principal directions.
struct Cells {
    dim: usize,
    database_len: usize,
    /// The indexed entries' unit vectors [n x dim], in database order.
    vectors: Vec<f32>,
    /// The database row of each of them.
    kept: Vec<usize>,
    centroids: Vec<f32>,
    offsets: Vec<usize>,
    /// Entry (into `vectors`) at each place of cell order.
    order: Vec<usize>,
    /// Principal directions, largest first [m x dim], and the share of the second moment
    /// each holds.
    directions: Vec<f32>,
    variance: Vec<f64>,
    /// Seconds of k-means and the directions, and of assigning every entry its cell.
    train_s: f64,
    assign_s: f64,
}

impl Cells {
    fn new(database: Rows, allowed: Option<&[bool]>, params: &IvfParams) -> Self {
        let dim = database.dim;
        let database_len = database.len();
        if let Some(a) = allowed {
            assert_eq!(a.len(), database_len, "one mask entry per database row");
        }
        let kept: Vec<usize> = (0..database_len)
            .filter(|&r| allowed.is_none_or(|a| a[r]))
            .collect();
        let vectors: Vec<f32> = l2_normalized(
            &kept
                .iter()
                .flat_map(|&r| database.data[r * dim..(r + 1) * dim].iter().copied())
                .collect::<Vec<_>>(),
            dim,
        );
        let nlist = params.lists_for(kept.len());
        let mut rng = Rng::new(params.seed);
        // A seeded sample of the entries trains the centres and the directions.
        let want = (nlist * params.train_per_list).min(kept.len());
        let mut pick: Vec<usize> = (0..kept.len()).collect();
        for i in 0..want {
            let j = i + rng.below(pick.len() - i);
            pick.swap(i, j);
        }
        let sample: Vec<f32> = pick[..want]
            .iter()
            .flat_map(|&i| vectors[i * dim..(i + 1) * dim].iter().copied())
            .collect();
        let started = std::time::Instant::now();
        let centroids = if kept.is_empty() {
            vec![0.0; dim]
        } else {
            train::spherical_kmeans(&sample, dim, nlist, params.iterations, &mut rng)
        };
        let (directions, variance) = if kept.is_empty() {
            (Vec::new(), Vec::new())
        } else {
            let n = (sample.len() / dim).min(16_384);
            train::principal_directions(&sample[..n * dim], dim)
        };
        let train_s = started.elapsed().as_secs_f64();
        let cell = train::nearest_cells(&vectors, &centroids, dim);
        let assign_s = started.elapsed().as_secs_f64() - train_s;
        // Counting sort by cell; within a cell rows stay in database order.
        let mut offsets = vec![0usize; nlist + 1];
        for &c in &cell {
            offsets[c + 1] += 1;
        }
        for c in 0..nlist {
            offsets[c + 1] += offsets[c];
        }
        let mut order = vec![0usize; kept.len()];
        let mut next = offsets.clone();
        for (i, &c) in cell.iter().enumerate() {
            order[next[c]] = i;
            next[c] += 1;
        }
        Cells {
            dim,
            database_len,
            vectors,
            kept,
            centroids,
            offsets,
            order,
            directions,
            variance,
            train_s,
            assign_s,
        }
    }

    /// The share of the second moment the first `r` directions hold (1: the full vectors).
    fn variance_held(&self, reduce: usize) -> f64 {
        if reduce == 0 || reduce >= self.dim {
            1.0
        } else {
            self.variance[..reduce].iter().sum()
        }
    }

    /// The index scanning in `reduce` directions (0: the full vectors), keeping `rerank`
    /// candidates beyond k for the second ranking, probing `nprobe` cells unless told.
    fn index(&self, reduce: usize, rerank: usize, nprobe: usize, half: bool) -> IvfIndex {
        let dim = self.dim;
        let reduce = if reduce >= dim { 0 } else { reduce };
        let directions = self.directions[..reduce * dim].to_vec();
        let in_cells: Vec<f32> = self
            .order
            .iter()
            .flat_map(|&i| self.vectors[i * dim..(i + 1) * dim].iter().copied())
            .collect();
        let (scanned, full) = if directions.is_empty() {
            (in_cells, None)
        } else {
            let reduced = train::project(&in_cells, dim, &directions);
            (reduced, Some(Store::new(in_cells, half)))
        };
        let n = self.kept.len();
        let scan_dim = scanned.len() / n.max(1);
        let block_start = train::blocks_of(&self.offsets);
        let blocks = train::to_blocks(&scanned, scan_dim.max(1), &self.offsets, &block_start);
        IvfIndex {
            dim,
            scan_centroids: scan_space(&self.centroids, dim, &directions),
            centroids: self.centroids.clone(),
            directions,
            offsets: self.offsets.clone(),
            block_start,
            rows: self.order.iter().map(|&i| self.kept[i] as u32).collect(),
            blocks: Store::new(blocks, half),
            full,
            database_len: self.database_len,
            rerank,
            nprobe,
            measured: None,
            metadata: HashMap::new(),
        }
    }
}

impl IvfIndex {
    /// Build from a database (normalised here for cosine); only the `allowed` rows are
    /// indexed (None: all). The parameters `params` leaves open are chosen for its target
    /// on `probe`, and the agreement of the result measured there ([`Self::measured`]).
    pub fn build(
        database: Rows,
        allowed: Option<&[bool]>,
        params: &IvfParams,
        probe: &Probe,
    ) -> Self {
        let cells = Cells::new(database, allowed, params);
        tune::tuned(&cells, params, probe)
    }

    /// What the index measured of itself when it was built.
    pub fn measured(&self) -> Option<&Measured> {
        self.measured.as_ref()
    }

    /// Cells a search scans unless told.
    pub fn nprobe(&self) -> usize {
        self.nprobe
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn nlist(&self) -> usize {
        self.offsets.len() - 1
    }

    /// Entries indexed (the allowed rows).
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    pub fn is_half(&self) -> bool {
        self.blocks.is_half()
    }

    /// The dimension cells are scanned in.
    fn scan_dim(&self) -> usize {
        if self.directions.is_empty() {
            self.dim
        } else {
            self.directions.len() / self.dim
        }
    }

    /// Bytes the index holds (vectors, centres, rows, offsets), whether in memory or
    /// mapped (a mapped index holds only the pages that searches touched).
    pub fn bytes(&self) -> usize {
        let per = if self.is_half() { 2 } else { 4 };
        let vectors = (self.blocks.len() + self.full.as_ref().map_or(0, Store::len)) * per;
        let small = self.centroids.len() + self.scan_centroids.len() + self.directions.len();
        vectors + self.rows.len() * 4 + small * 4 + self.offsets.len() * 16
    }

    /// The top `k` rows of each query by cosine, scanning the `nprobe` nearest cells (None:
    /// the index's own choice);
    /// `exclude` names one row per query never to return. Missing candidates (fewer than
    /// `k` entries in the cells scanned) are padded with -1 / -inf.
    pub fn search(
        &self,
        queries: Rows,
        k: usize,
        nprobe: Option<usize>,
        exclude: Option<&[Option<usize>]>,
    ) -> Neighbours {
        assert_eq!(queries.dim, self.dim, "dimensions differ");
        let nprobe = nprobe.unwrap_or(self.nprobe);
        let q = l2_normalized(queries.data, self.dim);
        let scanned_q = scan_space(&q, self.dim, &self.directions);
        let reduced = !self.directions.is_empty();
        let keep = if reduced { k + self.rerank } else { k };
        let tops = self.scan(&scanned_q, keep, nprobe, exclude);
        let tops = if reduced {
            self.rerank(&q, tops, k)
        } else {
            tops.into_iter()
                .map(|t| {
                    t.sorted()
                        .iter()
                        .map(|&(s, e)| (s, self.rows[e as usize]))
                        .collect()
                })
                .collect()
        };
        // Best first, ties to the lower database row (as the exact search).
        let mut merged = Vec::with_capacity(tops.len());
        for mut found in tops {
            found.sort_by(rank_order);
            let mut top = RunningTopK::new(k);
            for (s, r) in found {
                top.push(s, r);
            }
            merged.push(top);
        }
        crate::collect_neighbours(merged, k)
    }

    /// The best `keep` entries (scores in the scanned space, entry indices) of each query
    /// `q` [nq x scan_dim].
    fn scan(
        &self,
        q: &[f32],
        keep: usize,
        nprobe: usize,
        exclude: Option<&[Option<usize>]>,
    ) -> Vec<RunningTopK> {
        let dim = self.scan_dim();
        let nq = q.len() / dim;
        let nprobe = nprobe.clamp(1, self.nlist());
        let coarse = search(
            Rows { data: q, dim },
            Rows {
                data: &self.scan_centroids,
                dim,
            },
            nprobe,
            Similarity::Dot,
            None,
            None,
        );
        // The queries that probe each cell.
        let mut probing: Vec<Vec<u32>> = vec![Vec::new(); self.nlist()];
        for (qi, cells) in coarse.index.chunks_exact(nprobe).enumerate() {
            for &c in cells.iter().filter(|&&c| c >= 0) {
                probing[c as usize].push(qi as u32);
            }
        }
        let skip_of = |qi: usize| exclude.and_then(|e| e[qi]);
        // Cell `c`'s blocks in the store.
        let per_block = LANES * dim;
        let cell_span =
            |c: usize| self.block_start[c] * per_block..self.block_start[c + 1] * per_block;
        // The scores of some queries against a cell's padded entries, `width` a query.
        let cell_scores = |blocks: &[f32], queries: &[&[f32]], out: &mut Vec<f32>| {
            let width = blocks.len() / dim;
            out.resize(width * QUERY_TILE, 0.0);
            crate::kernel::scores(queries, blocks, dim, out);
            width
        };
        // A floor for each query's keep-th score, from its nearest cell alone: whatever
        // scores below it cannot be among the query's best, however the cells are split
        // between workers (so every worker's lists start with a high bar, not empty).
        let floor: Vec<f32> = (0..nq)
            .into_par_iter()
            .map(|qi| {
                let c = coarse.index[qi * nprobe];
                if c < 0 {
                    return f32::NEG_INFINITY;
                }
                let (base, end) = (self.offsets[c as usize], self.offsets[c as usize + 1]);
                if end - base < keep.max(1) {
                    return f32::NEG_INFINITY;
                }
                let (mut scratch, mut scores) = (Vec::new(), Vec::new());
                let blocks = self.blocks.get(cell_span(c as usize), &mut scratch);
                cell_scores(blocks, &[&q[qi * dim..(qi + 1) * dim]], &mut scores);
                let skip = skip_of(qi);
                let mut s: Vec<f32> = scores[..end - base]
                    .iter()
                    .zip(&self.rows[base..end])
                    .filter(|(_, &r)| Some(r as usize) != skip)
                    .map(|(&s, _)| s)
                    .collect();
                if s.len() < keep.max(1) {
                    return f32::NEG_INFINITY;
                }
                let kth = s.len() - keep.max(1);
                *s.select_nth_unstable_by(kth, f32::total_cmp).1
            })
            .collect();
        // Cell by cell, each cell read once for all the queries that probe it; each
        // worker keeps one running list per query across the cells it scans (the bar
        // rises early, so few candidates are inserted), merged at the end (the order of
        // candidates is total, so the merge is exact).
        let scan_cell = |mut tops: Vec<RunningTopK>, (c, qs): (usize, &Vec<u32>)| {
            let (base, end) = (self.offsets[c], self.offsets[c + 1]);
            if qs.is_empty() || end == base {
                return tops;
            }
            let (mut scratch, mut scores) = (Vec::new(), Vec::new());
            // Read (from half floats: converted) once for all the cell's queries.
            let blocks = self.blocks.get(cell_span(c), &mut scratch);
            for ids in qs.chunks(QUERY_TILE) {
                let tile: Vec<&[f32]> = ids
                    .iter()
                    .map(|&qi| &q[qi as usize * dim..(qi as usize + 1) * dim])
                    .collect();
                let width = cell_scores(blocks, &tile, &mut scores);
                for (i, &qi) in ids.iter().enumerate() {
                    let skip = skip_of(qi as usize);
                    tops[qi as usize].push_scores(
                        &scores[i * width..i * width + (end - base)],
                        base as u32,
                        floor[qi as usize],
                        |e| Some(self.rows[e as usize] as usize) != skip,
                    );
                }
            }
            tops
        };
        // A few long runs of cells per worker (not rayon's fine splits): every run starts
        // its lists empty, so short runs would insert far more candidates.
        let run = self
            .nlist()
            .div_ceil(4 * rayon::current_num_threads())
            .max(1);
        probing
            .par_chunks(run)
            .enumerate()
            .map(|(r, cells)| {
                let tops = vec![RunningTopK::new(keep); nq];
                cells
                    .iter()
                    .enumerate()
                    .fold(tops, |tops, (i, qs)| scan_cell(tops, (r * run + i, qs)))
            })
            .reduce(
                || vec![RunningTopK::new(keep); nq],
                |mut a, b| {
                    for (top, other) in a.iter_mut().zip(b) {
                        for (s, r) in other.items {
                            top.push(s, r);
                        }
                    }
                    a
                },
            )
    }

    /// Each query's candidates scored again by the full vectors: its best `k` (score,
    /// database row).
    fn rerank(&self, q: &[f32], tops: Vec<RunningTopK>, k: usize) -> Vec<Vec<(f32, u32)>> {
        let full = self
            .full
            .as_ref()
            .expect("a reduced index keeps its full vectors");
        let dim = self.dim;
        tops.into_par_iter()
            .enumerate()
            .map(|(qi, top)| {
                let query = &q[qi * dim..(qi + 1) * dim];
                let mut scratch = Vec::new();
                let mut found: Vec<(f32, u32)> = top
                    .items
                    .iter()
                    .map(|&(_, e)| {
                        let e = e as usize;
                        let v = full.get(e * dim..(e + 1) * dim, &mut scratch);
                        (crate::dot(query, v), self.rows[e])
                    })
                    .collect();
                found.sort_by(rank_order);
                found.truncate(k);
                found
            })
            .collect()
    }
}

/// Unit vectors [n x dim] in the scanned space: projected on `directions`, or as they are.
fn scan_space(vectors: &[f32], dim: usize, directions: &[f32]) -> Vec<f32> {
    if directions.is_empty() {
        vectors.to_vec()
    } else {
        train::project(vectors, dim, directions)
    }
}

#[cfg(test)]
mod tests;
