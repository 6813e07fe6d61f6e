//! Approximate cosine search by an inverted file (IVF), the way faiss's `IndexIVFFlat`
//! shapes it: spherical k-means cuts the database into `nlist` cells; each cell's vectors
//! lie together, and a query scans only the `nprobe` cells whose centres are nearest.
//!
//! Why this and not a graph: a batch of queries is searched cell by cell, every cell as
//! one matrix product against the queries that probe it, so the work runs at the speed of
//! the exact search's kernels instead of one pointer chase per visited node; a single
//! query (an image placed in a map) scans `nprobe` contiguous runs of memory. With
//! `nprobe = nlist` it is the exact search. The index is written as `liploc.ivf/1` and
//! read back memory-mapped, so a large map's index opens at once and costs the pages the
//! searches touch.

use crate::{l2_normalized, search, Neighbours, Rows, RunningTopK, Similarity};
use liploc_core::error::{Error, Result};
use liploc_core::format::FormatTag;
use liploc_core::rng::Rng;
use liploc_core::tensorfile::{write_tensor_file, TensorData, TensorFile};
use rayon::prelude::*;
use std::collections::HashMap;
use std::ops::Range;
use std::path::Path;

/// Cells scanned per query unless told: on the scale benchmark's million entries (4 000
/// cells) the top-1 of 99 % of queries agrees with exact search (docs/results/scale.md).
pub const DEFAULT_NPROBE: usize = 64;

pub const IVF_FORMAT: FormatTag = FormatTag::new("liploc.ivf", 1);

/// How an IVF index is built.
#[derive(Debug, Clone, PartialEq)]
pub struct IvfParams {
    /// Cells (0: about 4 sqrt(n), faiss's rule of thumb).
    pub nlist: usize,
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
            train_per_list: 64,
            iterations: 10,
            seed: 42,
            half: false,
        }
    }
}

impl IvfParams {
    /// The parameters as a saved index records them.
    pub fn describe(&self) -> String {
        format!(
            "nlist {}, {} training points per cell, {} iterations, seed {}, {} vectors",
            if self.nlist == 0 {
                "auto".to_string()
            } else {
                self.nlist.to_string()
            },
            self.train_per_list,
            self.iterations,
            self.seed,
            if self.half { "f16" } else { "f32" }
        )
    }

    /// The cells for `n` vectors: as given, else about 4 sqrt(n); never more than `n`.
    pub fn lists_for(&self, n: usize) -> usize {
        let auto = (4.0 * (n as f64).sqrt()).round() as usize;
        (if self.nlist == 0 { auto } else { self.nlist }).clamp(1, n.max(1))
    }
}

/// The cells' vectors, in cell order: owned, or read in place from an index file.
enum Store {
    F32(Vec<f32>),
    F16(Vec<u16>),
    Mapped {
        file: TensorFile,
        span: Range<usize>,
        half: bool,
    },
}

pub struct IvfIndex {
    dim: usize,
    /// Unit-length cell centres [nlist x dim].
    centroids: Vec<f32>,
    /// Cell `c` holds entries `offsets[c]..offsets[c + 1]`.
    offsets: Vec<usize>,
    /// The database row of each entry.
    rows: Vec<u32>,
    store: Store,
    /// Rows of the database the index was built from (masked rows included).
    database_len: usize,
    /// The header metadata of the file it was read from (empty when built here).
    pub metadata: HashMap<String, String>,
}

/// k-means on the unit sphere: centres are normalised means; a cell left empty takes a
/// random member of the largest cell, so every centre serves.
fn spherical_kmeans(
    sample: &[f32],
    dim: usize,
    nlist: usize,
    iterations: usize,
    rng: &mut Rng,
) -> Vec<f32> {
    let n = sample.len() / dim;
    // Seeded from part of the sample (enough that no group is missing from it).
    let seeding = n.min((4 * nlist).max(2048));
    let mut centroids = kmeans_plus_plus(&sample[..seeding * dim], dim, nlist, rng);
    for _ in 0..iterations {
        let assign = nearest_cells(sample, &centroids, dim);
        let mut sums = vec![0f64; nlist * dim];
        let mut counts = vec![0usize; nlist];
        for (r, &c) in assign.iter().enumerate() {
            counts[c] += 1;
            for (s, v) in sums[c * dim..(c + 1) * dim]
                .iter_mut()
                .zip(&sample[r * dim..])
            {
                *s += *v as f64;
            }
        }
        for c in 0..nlist {
            if counts[c] == 0 {
                let largest = (0..nlist).max_by_key(|&c| counts[c]).expect("cells");
                let members: Vec<usize> = (0..n).filter(|&r| assign[r] == largest).collect();
                let r = members[rng.below(members.len())];
                centroids[c * dim..(c + 1) * dim].copy_from_slice(&sample[r * dim..(r + 1) * dim]);
                continue;
            }
            for (dst, s) in centroids[c * dim..(c + 1) * dim]
                .iter_mut()
                .zip(&sums[c * dim..])
            {
                *dst = *s as f32;
            }
        }
        crate::l2_normalize(&mut centroids, dim);
    }
    centroids
}

/// k-means++ seeding on `points` (unit vectors): each next centre drawn with probability
/// proportional to its squared distance from the nearest centre so far, so that no group of
/// points starts without a centre of its own (random seeding leaves some to share one,
/// and Lloyd's iterations rarely part them again).
fn kmeans_plus_plus(points: &[f32], dim: usize, nlist: usize, rng: &mut Rng) -> Vec<f32> {
    let n = points.len() / dim;
    let mut centroids = Vec::with_capacity(nlist * dim);
    let mut nearest = vec![f32::INFINITY; n];
    let mut next = rng.below(n);
    for _ in 0..nlist {
        let c = &points[next * dim..(next + 1) * dim];
        centroids.extend_from_slice(c);
        nearest.par_iter_mut().enumerate().for_each(|(r, best)| {
            // |a - b|^2 = 2 - 2 a.b for unit vectors.
            let d2 = (2.0 - 2.0 * crate::dot(c, &points[r * dim..(r + 1) * dim])).max(0.0);
            *best = best.min(d2);
        });
        let total: f64 = nearest.iter().map(|&d| d as f64).sum();
        if total <= 0.0 {
            next = rng.below(n);
            continue;
        }
        let mut target = rng.f() * total;
        next = n - 1;
        for (r, &d) in nearest.iter().enumerate() {
            target -= d as f64;
            if target < 0.0 {
                next = r;
                break;
            }
        }
    }
    centroids
}

/// The nearest centre of each unit vector.
fn nearest_cells(vectors: &[f32], centroids: &[f32], dim: usize) -> Vec<usize> {
    let nn = search(
        Rows { data: vectors, dim },
        Rows {
            data: centroids,
            dim,
        },
        1,
        Similarity::Dot,
        None,
        None,
    );
    nn.index.iter().map(|&c| c as usize).collect()
}

impl IvfIndex {
    /// Build from a database (normalised here for cosine); only the `allowed` rows are
    /// indexed (None: all).
    pub fn build(database: Rows, allowed: Option<&[bool]>, params: &IvfParams) -> Self {
        let dim = database.dim;
        let database_len = database.len();
        if let Some(a) = allowed {
            assert_eq!(a.len(), database_len, "one mask entry per database row");
        }
        let unit = l2_normalized(database.data, dim);
        let kept: Vec<usize> = (0..database_len)
            .filter(|&r| allowed.is_none_or(|a| a[r]))
            .collect();
        let nlist = params.lists_for(kept.len());
        let mut rng = Rng::new(params.seed);
        // A seeded sample of the kept rows trains the centres.
        let want = (nlist * params.train_per_list).min(kept.len());
        let mut pick = kept.clone();
        for i in 0..want {
            let j = i + rng.below(pick.len() - i);
            pick.swap(i, j);
        }
        let sample: Vec<f32> = pick[..want]
            .iter()
            .flat_map(|&r| unit[r * dim..(r + 1) * dim].iter().copied())
            .collect();
        let centroids = if kept.is_empty() {
            vec![0.0; dim]
        } else {
            spherical_kmeans(&sample, dim, nlist, params.iterations, &mut rng)
        };
        let kept_vectors: Vec<f32> = kept
            .iter()
            .flat_map(|&r| unit[r * dim..(r + 1) * dim].iter().copied())
            .collect();
        drop(unit);
        let cell = nearest_cells(&kept_vectors, &centroids, dim);
        // Counting sort by cell; within a cell rows stay in database order.
        let mut offsets = vec![0usize; nlist + 1];
        for &c in &cell {
            offsets[c + 1] += 1;
        }
        for c in 0..nlist {
            offsets[c + 1] += offsets[c];
        }
        let mut next = offsets.clone();
        let mut rows = vec![0u32; kept.len()];
        let mut vectors = vec![0f32; kept.len() * dim];
        for (i, &c) in cell.iter().enumerate() {
            let at = next[c];
            next[c] += 1;
            rows[at] = kept[i] as u32;
            vectors[at * dim..(at + 1) * dim]
                .copy_from_slice(&kept_vectors[i * dim..(i + 1) * dim]);
        }
        let store = if params.half {
            Store::F16(
                vectors
                    .iter()
                    .map(|&v| half::f16::from_f32(v).to_bits())
                    .collect(),
            )
        } else {
            Store::F32(vectors)
        };
        IvfIndex {
            dim,
            centroids,
            offsets,
            rows,
            store,
            database_len,
            metadata: HashMap::new(),
        }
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
        matches!(self.store, Store::F16(_) | Store::Mapped { half: true, .. })
    }

    /// Bytes the index holds (vectors, centres, rows, offsets), whether in memory or
    /// mapped (a mapped index holds only the pages that searches touched).
    pub fn bytes(&self) -> usize {
        let per = if self.is_half() { 2 } else { 4 };
        self.rows.len() * (self.dim * per + 4) + self.centroids.len() * 4 + self.offsets.len() * 8
    }

    /// Cell `c`'s vectors as f32: in place, or converted from half floats into `scratch`.
    fn cell<'a>(&'a self, c: usize, scratch: &'a mut Vec<f32>) -> &'a [f32] {
        let span = self.offsets[c] * self.dim..self.offsets[c + 1] * self.dim;
        let bits: &[u16] = match &self.store {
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

    /// The top `k` rows of each query by cosine, scanning the `nprobe` nearest cells;
    /// `exclude` names one row per query never to return. Missing candidates (fewer than
    /// `k` entries in the cells scanned) are padded with -1 / -inf.
    pub fn search(
        &self,
        queries: Rows,
        k: usize,
        nprobe: usize,
        exclude: Option<&[Option<usize>]>,
    ) -> Neighbours {
        assert_eq!(queries.dim, self.dim, "dimensions differ");
        let dim = self.dim;
        let nq = queries.len();
        let q = l2_normalized(queries.data, dim);
        let nprobe = nprobe.clamp(1, self.nlist());
        let coarse = search(
            Rows { data: &q, dim },
            Rows {
                data: &self.centroids,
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
        // A floor for each query's k-th score, from its nearest cell alone: whatever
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
                if end - base < k.max(1) {
                    return f32::NEG_INFINITY;
                }
                let mut scratch = Vec::new();
                let vectors = self.cell(c as usize, &mut scratch);
                let mut scores = vec![0f32; end - base];
                crate::kernel::scores(&[&q[qi * dim..(qi + 1) * dim]], vectors, dim, &mut scores);
                let skip = exclude.and_then(|e| e[qi]);
                let mut s: Vec<f32> = scores
                    .iter()
                    .zip(&self.rows[base..end])
                    .filter(|(_, &r)| Some(r as usize) != skip)
                    .map(|(&s, _)| s)
                    .collect();
                if s.len() < k.max(1) {
                    return f32::NEG_INFINITY;
                }
                let kth = s.len() - k.max(1);
                *s.select_nth_unstable_by(kth, f32::total_cmp).1
            })
            .collect();
        // Cell by cell, each cell's vectors read once for all the queries that probe it;
        // each worker keeps one running top-K per query across the cells it scans (the
        // bar rises early, so few candidates are inserted), and the workers' lists are
        // merged at the end (the order of candidates is total, so the merge is exact).
        let scan = |mut tops: Vec<RunningTopK>, (c, qs): (usize, &Vec<u32>)| {
            let (base, end) = (self.offsets[c], self.offsets[c + 1]);
            if qs.is_empty() || end == base {
                return tops;
            }
            let (mut scratch, mut candidates) = (Vec::new(), Vec::new());
            let vectors = self.cell(c, &mut scratch);
            let rows = &self.rows[base..end];
            let query_rows: Vec<&[f32]> = qs
                .iter()
                .map(|&qi| &q[qi as usize * dim..(qi as usize + 1) * dim])
                .collect();
            let mut scores = vec![0f32; rows.len() * crate::kernel::QUERY_TILE];
            for (chunk, ids) in query_rows
                .chunks(crate::kernel::QUERY_TILE)
                .zip(qs.chunks(crate::kernel::QUERY_TILE))
            {
                crate::kernel::scores(chunk, vectors, dim, &mut scores);
                for (i, &qi) in ids.iter().enumerate() {
                    let skip = exclude.and_then(|e| e[qi as usize]);
                    let cell_scores = scores[i * rows.len()..(i + 1) * rows.len()].iter();
                    let kept = cell_scores
                        .zip(rows)
                        .map(|(&s, &r)| (s, r))
                        .filter(|&(_, r)| Some(r as usize) != skip);
                    tops[qi as usize].push_all(kept, floor[qi as usize], &mut candidates);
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
        let merged = probing
            .par_chunks(run)
            .enumerate()
            .map(|(r, cells)| {
                let tops = vec![RunningTopK::new(k); nq];
                cells
                    .iter()
                    .enumerate()
                    .fold(tops, |tops, (i, qs)| scan(tops, (r * run + i, qs)))
            })
            .reduce(
                || vec![RunningTopK::new(k); nq],
                |mut a, b| {
                    for (top, other) in a.iter_mut().zip(b) {
                        for (s, r) in other.items {
                            top.push(s, r);
                        }
                    }
                    a
                },
            );
        crate::collect_neighbours(merged, k)
    }

    /// Write as `liploc.ivf/1`; `metadata` names what it indexes (see [`Self::open`]).
    pub fn write(&self, path: &Path, mut metadata: HashMap<String, String>) -> Result<()> {
        let offsets: Vec<i64> = self.offsets.iter().map(|&o| o as i64).collect();
        let rows: Vec<i64> = self.rows.iter().map(|&r| r as i64).collect();
        let (n, dim) = (self.rows.len(), self.dim);
        let mut scratch = Vec::new();
        let vectors: Vec<f32>;
        let bits: Vec<u16>;
        let data = match &self.store {
            Store::F32(v) => TensorData::F32(v),
            Store::F16(v) => TensorData::F16(v),
            Store::Mapped { .. } => {
                // Rewritten from a mapped index: gathered through the cells.
                if self.is_half() {
                    bits = (0..self.nlist())
                        .flat_map(|c| {
                            self.cell(c, &mut scratch)
                                .iter()
                                .map(|&v| half::f16::from_f32(v).to_bits())
                                .collect::<Vec<_>>()
                        })
                        .collect();
                    TensorData::F16(&bits)
                } else {
                    vectors = (0..self.nlist())
                        .flat_map(|c| self.cell(c, &mut scratch).to_vec())
                        .collect();
                    TensorData::F32(&vectors)
                }
            }
        };
        metadata.insert("database_rows".into(), self.database_len.to_string());
        metadata.insert(
            "vector_type".into(),
            if self.is_half() { "f16" } else { "f32" }.into(),
        );
        write_tensor_file(
            path,
            IVF_FORMAT,
            vec![
                (
                    "centroids",
                    vec![self.nlist(), dim],
                    TensorData::F32(&self.centroids),
                ),
                ("offsets", vec![self.nlist() + 1], TensorData::I64(&offsets)),
                ("rows", vec![n], TensorData::I64(&rows)),
                ("vectors", vec![n, dim], data),
            ],
            metadata,
        )
    }

    /// Read a `liploc.ivf/1` file, its vectors memory-mapped (only the pages searches
    /// touch become resident); the shapes and offsets are checked.
    pub fn open(path: &Path) -> Result<Self> {
        let file = TensorFile::open(path, IVF_FORMAT)?;
        let (cshape, centroids) = file.f32("centroids")?;
        let (oshape, offsets) = file.i64("offsets")?;
        let (rshape, rows) = file.i64("rows")?;
        let half = file.meta("vector_type")? == "f16";
        let dtype = if half {
            safetensors::Dtype::F16
        } else {
            safetensors::Dtype::F32
        };
        let (vshape, span) = file.span("vectors", dtype)?;
        let bad = |what: String| Error::invalid(path, what);
        let (nlist, dim) = match cshape[..] {
            [l, d] if l > 0 && d > 0 => (l, d),
            _ => return Err(bad(format!("centroids of shape {cshape:?}"))),
        };
        let n = rshape.first().copied().unwrap_or(0);
        let database_len: usize = file
            .meta("database_rows")?
            .parse()
            .map_err(|_| bad("bad database_rows".into()))?;
        let monotone = offsets.windows(2).all(|w| w[0] <= w[1]);
        if oshape != [nlist + 1]
            || vshape != [n, dim]
            || offsets.first() != Some(&0)
            || offsets.last() != Some(&(n as i64))
            || !monotone
            || rows.iter().any(|&r| r < 0 || r as usize >= database_len)
        {
            return Err(bad(format!(
                "inconsistent index: centroids {cshape:?}, offsets {oshape:?}, rows {rshape:?}, vectors {vshape:?}"
            )));
        }
        Ok(IvfIndex {
            dim,
            centroids,
            offsets: offsets.iter().map(|&o| o as usize).collect(),
            rows: rows.iter().map(|&r| r as u32).collect(),
            metadata: file.metadata.clone(),
            store: Store::Mapped { file, span, half },
            database_len,
        })
    }

    /// The index saved at `path` if it was built from the database `identity` names
    /// ([`liploc_core::tensorfile::TensorFile::identity`]) with `params`; else one made by
    /// `build` and saved there (atomically) for the next run. Says which on `log`.
    pub fn open_or_build(
        path: &Path,
        identity: &str,
        params: &IvfParams,
        build: impl FnOnce() -> Result<IvfIndex>,
        log: impl Fn(&str),
    ) -> Result<Self> {
        let built_with = params.describe();
        if path.exists() {
            let saved = IvfIndex::open(path).map_err(|e| {
                Error::invalid(
                    path,
                    format!("unreadable saved index ({e}); delete it to rebuild"),
                )
            })?;
            let get = |k: &str| saved.metadata.get(k).map(String::as_str);
            if get("indexes") == Some(identity) && get("built_with") == Some(&built_with) {
                log(&format!("read the saved index {}", path.display()));
                return Ok(saved);
            }
            log(&format!(
                "{} indexes another map or other parameters: rebuilding it",
                path.display()
            ));
        }
        let started = std::time::Instant::now();
        let index = build()?;
        let provenance = liploc_core::provenance::Provenance::new(
            "liploc-search",
            env!("CARGO_PKG_VERSION"),
            serde_json::json!({ "built_with": built_with, "indexes": identity }),
        );
        let meta = HashMap::from([
            ("indexes".to_string(), identity.to_string()),
            ("built_with".to_string(), built_with),
            (
                "provenance".to_string(),
                serde_json::to_string(&provenance).expect("serialises"),
            ),
        ]);
        index.write(path, meta)?;
        log(&format!(
            "built an index of {} cells in {:.1} s, saved as {}",
            index.nlist(),
            started.elapsed().as_secs_f64(),
            path.display()
        ));
        Ok(index)
    }
}

#[cfg(test)]
mod tests;
