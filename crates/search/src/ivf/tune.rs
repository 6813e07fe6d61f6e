//! An index that measures itself. A sample of the queries about to be searched (or, for
//! an index saved before its queries exist, of its own entries, each searched without
//! itself) is searched exactly and through the index. Half of the sample chooses the
//! parameters left open (the directions scanned in, the candidates ranked again, the
//! cells probed): the cheapest setting, in multiply-adds a query, whose top-1 agreement
//! with the exact search meets the target. The other half measures the choice, so the
//! recorded estimate is not the figure the choice was made to pass.

use super::{Cells, IvfIndex, IvfParams};
use crate::{l2_normalized, search, Neighbours, Rows, Similarity};
use liploc_core::rng::Rng;

/// Queries sampled at most: half choose, half measure (a standard error of about 0.003 on
/// an agreement near 0.99).
const SAMPLE: usize = 2000;

/// Reductions tried when none is given (each below half the dimension, and only where
/// the directions hold enough of the variance for a second ranking to recover the rest).
const REDUCTIONS: [usize; 4] = [16, 32, 64, 128];
const LEAST_VARIANCE: f64 = 0.8;
/// Fewer queries than this measure too coarsely (a few images placed in a map): the
/// index's own entries are sampled instead, and the summary says so.
const FEWEST_QUERIES: usize = 200;
/// Candidates beyond k ranked again, tried when none is given.
const RERANKS: [usize; 3] = [8, 24, 72];
/// Scores this close are a tie: either row is the nearest (duplicate entries).
const TIE: f32 = 1e-6;

/// What an index is measured on.
pub struct Probe<'a> {
    /// Results per query the index will be asked for.
    pub k: usize,
    /// The queries to be searched, and the database row each must not return; None (or
    /// fewer than 200): the index's own entries, each searched without itself. Entries lie
    /// nearer their neighbours (the next frame of their drive) than most queries do, so an
    /// estimate on them is optimistic: docs/results/scale.md measures by how much.
    pub queries: Option<(Rows<'a>, Option<&'a [Option<usize>]>)>,
}

impl Probe<'static> {
    /// Measured on the index's own entries.
    pub fn entries(k: usize) -> Self {
        Probe { k, queries: None }
    }
}

/// What an index measured of itself when it was built (saved in its file).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Measured {
    /// `queries` or `map entries`.
    pub source: String,
    /// Queries the estimate was measured on (as many others chose the parameters).
    pub queries: usize,
    pub k: usize,
    pub target: f64,
    /// Share of the queries whose first result is the exact search's (or ties its score).
    pub top1_agreement: f64,
    /// Share of the exact search's top k among the index's.
    pub recall_at_k: f64,
    /// The setting: directions scanned in (0: the full vectors), candidates beyond k
    /// ranked again, cells probed.
    pub reduce: usize,
    pub rerank: usize,
    pub nprobe: usize,
    /// Share of the second moment the scanned directions hold.
    pub variance_held: f64,
    /// Which of reduce, rerank and nprobe were chosen here (the others were given).
    pub chosen: Vec<String>,
    /// Settings searched while choosing.
    pub settings_tried: usize,
    /// Where the build's time went (absent in files saved before it was recorded).
    #[serde(default)]
    pub seconds: BuildSeconds,
}

/// Seconds of each part of an index's build.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BuildSeconds {
    /// k-means on the training sample and the principal directions.
    pub train: f64,
    /// Every entry assigned to its nearest cell.
    pub assign: f64,
    /// The exact search of the measurement's sample.
    pub exact: f64,
    /// The searches that chose the setting, and the final layout and estimate.
    pub choose: f64,
}

impl Measured {
    pub fn met(&self) -> bool {
        self.top1_agreement >= self.target
    }

    /// One line for a summary.
    pub fn summary(&self) -> String {
        let scan = match self.reduce {
            0 => "the full vectors".to_string(),
            r => format!(
                "{r} directions ({:.1} % of the variance), k + {} ranked again",
                100.0 * self.variance_held,
                self.rerank
            ),
        };
        let how = if self.chosen.is_empty() {
            "as given".to_string()
        } else {
            format!(
                "{} chosen for the target {}",
                self.chosen.join(", "),
                self.target
            )
        };
        let t = &self.seconds;
        // Entries lie nearer their neighbours than a query of another drive does.
        let caveat = if self.source == "map entries" {
            ", optimistic: queries of other drives can agree far less"
        } else {
            ""
        };
        format!(
            "IVF index: top-1 agreement with exact search {:.3}, recall@{} {:.3} (estimated on {} {}{caveat}); nprobe {}, {scan}; {how}; built in {:.1} s (k-means {:.1}, cells {:.1}, exact answers {:.1}, choice {:.1})",
            self.top1_agreement, self.k, self.recall_at_k, self.queries, self.source, self.nprobe,
            t.train + t.assign + t.exact + t.choose, t.train, t.assign, t.exact, t.choose
        )
    }

    /// The warning a user must see when the estimate is below the target.
    pub fn warning(&self) -> Option<String> {
        if self.met() {
            return None;
        }
        let given: Vec<&str> = ["reduce", "rerank", "nprobe"]
            .into_iter()
            .filter(|p| !self.chosen.iter().any(|c| c == p))
            // Nothing is ranked again when the full vectors are scanned.
            .filter(|p| *p != "rerank" || self.reduce > 0)
            .collect();
        let advice = if given.is_empty() {
            "no setting met it (the best found is used)".to_string()
        } else {
            format!(
                "given --{}: leave {} to be chosen, or use --index exact",
                given.join(", --"),
                if given.len() == 1 { "it" } else { "them" }
            )
        };
        Some(format!(
            "warning: the IVF index's estimated top-1 agreement with exact search is {:.3}, below the target {} ({advice})",
            self.top1_agreement, self.target
        ))
    }
}

/// `x` to six decimals: a number JSON writes in few digits reads back as the same bits,
/// so a record read from a saved index writes out as it was first written.
fn six(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}

/// Queries with the exact search's answers.
struct Sample {
    /// Unit vectors [n x dim].
    vectors: Vec<f32>,
    /// Database row each must not return.
    exclude: Vec<Option<usize>>,
    truth: Neighbours,
}

impl Sample {
    fn len(&self) -> usize {
        self.exclude.len()
    }

    /// Top-1 agreement and recall@k of `index` searched at `nprobe`.
    fn score(&self, index: &IvfIndex, nprobe: usize, dim: usize) -> (f64, f64) {
        let got = index.search(
            Rows {
                data: &self.vectors,
                dim,
            },
            self.truth.k,
            Some(nprobe),
            Some(&self.exclude),
        );
        agreement(&self.truth, &got)
    }
}

/// Top-1 agreement and recall@k of `got` against `truth`.
fn agreement(truth: &Neighbours, got: &Neighbours) -> (f64, f64) {
    let k = truth.k;
    let (mut same, mut found, mut wanted) = (0usize, 0usize, 0usize);
    let rows = truth.index.chunks(k).zip(got.index.chunks(k));
    for (q, (want, have)) in rows.enumerate() {
        let tie = (got.score[q * k] - truth.score[q * k]).abs() <= TIE;
        same += usize::from(want[0] == have[0] || tie);
        let real: Vec<i64> = want.iter().copied().filter(|&r| r >= 0).collect();
        wanted += real.len();
        found += real.iter().filter(|r| have.contains(r)).count();
    }
    let queries = truth.index.len() / k.max(1);
    (
        same as f64 / queries.max(1) as f64,
        // Nothing to find (a one-entry map searched without itself): nothing missed.
        if wanted == 0 {
            1.0
        } else {
            found as f64 / wanted as f64
        },
    )
}

/// The two halves of the probe sample (one query: the same in both), the exact search's
/// answers computed, and the name of where they came from.
fn samples(cells: &Cells, probe: &Probe, k: usize, seed: u64) -> (Sample, Sample, &'static str) {
    let dim = cells.dim;
    let mut rng = Rng::new(seed ^ 0x5a5a_1234);
    let mut pick = |n: usize| -> Vec<usize> {
        let want = n.min(SAMPLE);
        let mut all: Vec<usize> = (0..n).collect();
        for i in 0..want {
            let j = i + rng.below(n - i);
            all.swap(i, j);
        }
        all.truncate(want);
        all
    };
    let (vectors, exclude, source) = match probe.queries {
        Some((rows, exclude)) if rows.len() >= FEWEST_QUERIES => {
            let picked = pick(rows.len());
            let v: Vec<f32> = picked
                .iter()
                .flat_map(|&q| rows.data[q * dim..(q + 1) * dim].iter().copied())
                .collect();
            let e: Vec<Option<usize>> =
                picked.iter().map(|&q| exclude.and_then(|e| e[q])).collect();
            (l2_normalized(&v, dim), e, "queries")
        }
        _ => {
            let picked = pick(cells.kept.len());
            let v = picked
                .iter()
                .flat_map(|&i| cells.vectors[i * dim..(i + 1) * dim].iter().copied())
                .collect();
            let e: Vec<Option<usize>> = picked.iter().map(|&i| Some(cells.kept[i])).collect();
            (v, e, "map entries")
        }
    };
    let halves: [Vec<usize>; 2] = if exclude.len() < 2 {
        [vec![0], vec![0]]
    } else {
        [0, 1].map(|h| (h..exclude.len()).step_by(2).collect())
    };
    let [choose, measure] = halves.map(|which| {
        let v: Vec<f32> = which
            .iter()
            .flat_map(|&q| vectors[q * dim..(q + 1) * dim].iter().copied())
            .collect();
        let e: Vec<Option<usize>> = which.iter().map(|&q| exclude[q]).collect();
        // The exact search over the indexed entries (the rows an index may return).
        let local: Vec<Option<usize>> = e
            .iter()
            .map(|r| r.and_then(|r| cells.kept.binary_search(&r).ok()))
            .collect();
        let mut truth = search(
            Rows { data: &v, dim },
            Rows {
                data: &cells.vectors,
                dim,
            },
            k,
            Similarity::Dot,
            None,
            Some(&local),
        );
        for r in truth.index.iter_mut().filter(|r| **r >= 0) {
            *r = cells.kept[*r as usize] as i64;
        }
        Sample {
            vectors: v,
            exclude: e,
            truth,
        }
    });
    (choose, measure, source)
}

/// The index `params` asks for, its open parameters chosen on `probe` and the result
/// measured there.
pub(super) fn tuned(cells: &Cells, params: &IvfParams, probe: &Probe) -> IvfIndex {
    let (dim, n) = (cells.dim, cells.kept.len());
    let nlist = cells.offsets.len() - 1;
    let fixed_reduce = params.reduce.map(|r| if r >= dim { 0 } else { r });
    if n == 0 {
        return cells.index(
            fixed_reduce.unwrap_or(0),
            params.rerank.unwrap_or(super::DEFAULT_RERANK),
            params.nprobe.unwrap_or(1).clamp(1, nlist),
            params.half,
        );
    }
    let k = probe.k.clamp(1, n);
    let started = std::time::Instant::now();
    let (choose, measure, source) = samples(cells, probe, k, params.seed);
    let exact_s = started.elapsed().as_secs_f64();
    // Chosen to meet the target by two standard errors of the choosing half, so that the
    // agreement over all queries is rarely below it by sampling alone (with one, the low
    // scale map's measured 0.989 against 0.991 estimated: docs/results/scale.md).
    let t = params.target;
    let target = (t + 2.0 * (t * (1.0 - t) / choose.len() as f64).sqrt()).min(1.0);
    let reductions: Vec<usize> = match fixed_reduce {
        Some(r) => vec![r],
        None => REDUCTIONS
            .into_iter()
            .filter(|&r| 2 * r <= dim && cells.variance_held(r) >= LEAST_VARIANCE)
            .chain([0])
            .collect(),
    };
    let probes: Vec<usize> = match params.nprobe {
        Some(p) => vec![p.clamp(1, nlist)],
        None => std::iter::successors(Some(1usize), |&p| (p < nlist).then(|| (2 * p).min(nlist)))
            .collect(),
    };
    // Multiply-adds a query: the coarse search, the probed cells, the second ranking.
    let cost = |r: usize, extra: usize, p: usize| -> f64 {
        let scan = if r == 0 { dim } else { r } as f64;
        let rank = if r == 0 { 0 } else { (k + extra) * dim } as f64;
        nlist as f64 * scan + p as f64 * (n as f64 / nlist as f64) * scan + rank
    };
    // (cost, reduce, rerank, nprobe, agreement): the cheapest that met the target, and
    // the most agreeing of the rest.
    let mut best: Option<(f64, usize, usize, usize, f64)> = None;
    let mut closest: Option<(f64, usize, usize, usize, f64)> = None;
    let mut tried = 0;
    for &r in &reductions {
        let reranks: Vec<usize> = match (r, params.rerank) {
            (0, _) => vec![0],
            (_, Some(e)) => vec![e],
            (_, None) => RERANKS.to_vec(),
        };
        // Not even one probe of this width can beat the best found: not laid out.
        if best.is_some_and(|b| reranks.iter().all(|&e| cost(r, e, 1) >= b.0)) {
            continue;
        }
        let mut index = cells.index(r, 0, 1, false);
        for extra in reranks {
            index.rerank = extra;
            let mut try_at = |p: usize| {
                tried += 1;
                let a = choose.score(&index, p, dim).0;
                let at = (cost(r, extra, p), r, extra, p, a);
                if closest.is_none_or(|c| a > c.4 || (a == c.4 && at.0 < c.0)) {
                    closest = Some(at);
                }
                a
            };
            let mut failed = 0;
            for &p in &probes {
                if best.is_some_and(|b| cost(r, extra, p) >= b.0) {
                    break;
                }
                if try_at(p) < target {
                    failed = p;
                    continue;
                }
                if params.nprobe.is_some() {
                    failed = p;
                }
                // Met at p, not at `failed`: narrow the gap by bisection.
                let mut met = p;
                while met - failed > (met / 8).max(1) {
                    let mid = (met + failed) / 2;
                    if try_at(mid) >= target {
                        met = mid;
                    } else {
                        failed = mid;
                    }
                }
                let at = (cost(r, extra, met), r, extra, met, 0.0);
                if best.is_none_or(|b| at.0 < b.0) {
                    best = Some(at);
                }
                break;
            }
        }
    }
    let (_, reduce, rerank, nprobe, _) = best.or(closest).expect("a setting was tried");
    let mut index = cells.index(reduce, rerank, nprobe, params.half);
    let (top1, recall) = measure.score(&index, nprobe, dim);
    let chosen = [
        ("reduce", params.reduce.is_none()),
        ("rerank", params.rerank.is_none() && reduce > 0),
        ("nprobe", params.nprobe.is_none()),
    ]
    .into_iter()
    .filter(|c| c.1)
    .map(|c| c.0.to_string())
    .collect();
    index.measured = Some(Measured {
        source: source.into(),
        queries: measure.len(),
        k,
        target: params.target,
        top1_agreement: six(top1),
        recall_at_k: six(recall),
        reduce,
        rerank,
        nprobe,
        variance_held: six(cells.variance_held(reduce)),
        chosen,
        settings_tried: tried,
        seconds: BuildSeconds {
            train: six(cells.train_s),
            assign: six(cells.assign_s),
            exact: six(exact_s),
            choose: six(started.elapsed().as_secs_f64() - exact_s),
        },
    });
    index
}
