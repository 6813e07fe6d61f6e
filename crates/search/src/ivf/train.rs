//! Building an IVF index: the cells (spherical k-means, seeded by k-means++), the
//! principal directions the cells are scanned in, and the kernel's block layout.

use super::LANES;
use crate::{search, Rows, Similarity};
use liploc_core::rng::Rng;
use rayon::prelude::*;

/// The first block of each cell (and the total at the end), for cells of `offsets`.
pub(super) fn blocks_of(offsets: &[usize]) -> Vec<usize> {
    let mut start = vec![0usize; offsets.len()];
    for c in 1..offsets.len() {
        start[c] = start[c - 1] + (offsets[c] - offsets[c - 1]).div_ceil(LANES);
    }
    start
}

/// Vectors [n x dim] in cell order laid out in the kernel's blocks: entry `e` of cell `c`
/// is lane `e % LANES` of the cell's block `e / LANES`, dimension-major inside the block,
/// the last block of a cell padded with zeros.
pub(super) fn to_blocks(
    vectors: &[f32],
    dim: usize,
    offsets: &[usize],
    block_start: &[usize],
) -> Vec<f32> {
    let nlist = offsets.len() - 1;
    let mut out = vec![0f32; block_start[nlist] * LANES * dim];
    for c in 0..nlist {
        for at in offsets[c]..offsets[c + 1] {
            let e = at - offsets[c];
            let block = (block_start[c] + e / LANES) * LANES * dim;
            for (d, &v) in vectors[at * dim..(at + 1) * dim].iter().enumerate() {
                out[block + d * LANES + e % LANES] = v;
            }
        }
    }
    out
}

/// k-means on the unit sphere ([`move_centres`]), every centre serving.
///
/// Lloyd's iterations with Hamerly's bounds: each point keeps a lower bound on its
/// similarity to its own centre and an upper bound on its similarity to any other. When a
/// centre moves by `d` (Euclidean, unit vectors), a similarity to it changes by at most
/// `d`, so the bounds widen by the drifts; a point whose lower bound still exceeds its upper
/// keeps its cell without a product. Only the others are scored again, so the result is
/// Lloyd's (the same cells, the same centres) at a fraction of the products once the
/// centres settle; an iteration in which no point changed cell ends it.
pub(super) fn spherical_kmeans(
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
    let mut assign = vec![usize::MAX; n];
    // Bounds start crossed: every point is scored in the first iteration.
    let mut own = vec![f32::NEG_INFINITY; n];
    let mut other = vec![f32::INFINITY; n];
    for _ in 0..iterations {
        let changed = rescore(sample, dim, &centroids, &mut assign, &mut own, &mut other);
        if changed == 0 {
            break;
        }
        let old = centroids.clone();
        move_centres(sample, dim, &assign, &mut centroids, rng);
        let drift: Vec<f32> = old
            .chunks_exact(dim)
            .zip(centroids.chunks_exact(dim))
            .map(|(a, b)| {
                a.iter()
                    .zip(b)
                    .map(|(x, y)| (x - y) * (x - y))
                    .sum::<f32>()
                    .sqrt()
            })
            .collect();
        // The largest drift, and the largest among the other centres for points of the
        // centre that drifted most.
        let (mut first, mut second, mut top) = (0f32, 0f32, 0usize);
        for (c, &d) in drift.iter().enumerate() {
            if d > first {
                (second, first, top) = (first, d, c);
            } else if d > second {
                second = d;
            }
        }
        for r in 0..n {
            let c = assign[r];
            own[r] -= drift[c];
            other[r] += if c == top { second } else { first };
        }
    }
    centroids
}

/// Each centre moved to the normalised mean of its points; an empty cell's to a random
/// member of the largest cell.
fn move_centres(
    points: &[f32],
    dim: usize,
    assign: &[usize],
    centroids: &mut [f32],
    rng: &mut Rng,
) {
    let (n, nlist) = (assign.len(), centroids.len() / dim);
    let mut sums = vec![0f64; nlist * dim];
    let mut counts = vec![0usize; nlist];
    for (r, &c) in assign.iter().enumerate() {
        counts[c] += 1;
        for (s, v) in sums[c * dim..(c + 1) * dim]
            .iter_mut()
            .zip(&points[r * dim..])
        {
            *s += *v as f64;
        }
    }
    for c in 0..nlist {
        if counts[c] == 0 {
            let largest = (0..nlist).max_by_key(|&c| counts[c]).expect("cells");
            let members: Vec<usize> = (0..n).filter(|&r| assign[r] == largest).collect();
            let r = members[rng.below(members.len())];
            centroids[c * dim..(c + 1) * dim].copy_from_slice(&points[r * dim..(r + 1) * dim]);
            continue;
        }
        for (dst, s) in centroids[c * dim..(c + 1) * dim]
            .iter_mut()
            .zip(&sums[c * dim..])
        {
            *dst = *s as f32;
        }
    }
    crate::l2_normalize(centroids, dim);
}

/// Scores again the points whose bounds no longer prove their cell (all at first):
/// their nearest centre, the similarity to it and to the second nearest. Returns how many
/// points changed cell.
fn rescore(
    points: &[f32],
    dim: usize,
    centroids: &[f32],
    assign: &mut [usize],
    own: &mut [f32],
    other: &mut [f32],
) -> usize {
    // The margin covers rounding in the products and drifts.
    const MARGIN: f32 = 1e-5;
    let unsure: Vec<usize> = (0..assign.len())
        .filter(|&r| own[r] - MARGIN <= other[r])
        .collect();
    if unsure.is_empty() {
        return 0;
    }
    let rows: Vec<f32> = unsure
        .iter()
        .flat_map(|&r| points[r * dim..(r + 1) * dim].iter().copied())
        .collect();
    let k = 2.min(centroids.len() / dim);
    let nn = search(
        Rows { data: &rows, dim },
        Rows {
            data: centroids,
            dim,
        },
        k,
        Similarity::Dot,
        None,
        None,
    );
    let mut changed = 0;
    for (i, &r) in unsure.iter().enumerate() {
        let best = nn.index[i * k] as usize;
        changed += usize::from(best != assign[r]);
        assign[r] = best;
        own[r] = nn.score[i * k];
        other[r] = if k > 1 {
            nn.score[i * k + 1]
        } else {
            f32::NEG_INFINITY
        };
    }
    changed
}

/// Plain Lloyd's iterations (every point scored every time): what the bounds must equal.
#[cfg(test)]
pub(super) fn spherical_kmeans_lloyd(
    sample: &[f32],
    dim: usize,
    nlist: usize,
    iterations: usize,
    rng: &mut Rng,
) -> Vec<f32> {
    let n = sample.len() / dim;
    let seeding = n.min((4 * nlist).max(2048));
    let mut centroids = kmeans_plus_plus(&sample[..seeding * dim], dim, nlist, rng);
    let mut previous: Option<Vec<usize>> = None;
    for _ in 0..iterations {
        let assign = nearest_cells(sample, &centroids, dim);
        if previous.as_ref() == Some(&assign) {
            break;
        }
        move_centres(sample, dim, &assign, &mut centroids, rng);
        previous = Some(assign);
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
pub(super) fn nearest_cells(vectors: &[f32], centroids: &[f32], dim: usize) -> Vec<usize> {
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

/// The principal directions of unit vectors (eigenvectors of their second moment,
/// largest first) as rows [dim x dim], and the share of the moment each holds: projecting
/// queries and entries on the first `r` keeps the dot products that rank neighbours as
/// well as any rank-`r` map can.
pub(super) fn principal_directions(sample: &[f32], dim: usize) -> (Vec<f32>, Vec<f64>) {
    let n = sample.len() / dim;
    let moment = sample
        .par_chunks(dim * 1024)
        .map(|rows| {
            let mut m = vec![0f64; dim * dim];
            for v in rows.chunks_exact(dim) {
                for (i, &a) in v.iter().enumerate() {
                    let a = a as f64;
                    for (mj, &b) in m[i * dim..(i + 1) * dim].iter_mut().zip(v) {
                        *mj += a * b as f64;
                    }
                }
            }
            m
        })
        .reduce(
            || vec![0f64; dim * dim],
            |mut a, b| {
                a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
                a
            },
        );
    let m = nalgebra::DMatrix::from_row_slice(dim, dim, &moment) / n.max(1) as f64;
    let eig = m.symmetric_eigen();
    let mut order: Vec<usize> = (0..dim).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let total: f64 = eig.eigenvalues.iter().map(|v| v.max(0.0)).sum();
    let directions = order
        .iter()
        .flat_map(|&k| {
            eig.eigenvectors
                .column(k)
                .iter()
                .map(|&v| v as f32)
                .collect::<Vec<_>>()
        })
        .collect();
    let share = order
        .iter()
        .map(|&k| eig.eigenvalues[k].max(0.0) / total.max(f64::MIN_POSITIVE))
        .collect();
    (directions, share)
}

/// `rows` [n x dim] projected on `directions` [r x dim]: [n x r].
pub(super) fn project(rows: &[f32], dim: usize, directions: &[f32]) -> Vec<f32> {
    let r = directions.len() / dim;
    let n = rows.len() / dim;
    let mut out = vec![0f32; n * r];
    const BLOCK: usize = 1024;
    out.par_chunks_mut(BLOCK * r)
        .zip(rows.par_chunks(BLOCK * dim))
        .for_each(|(o, v)| {
            crate::gemm_scores(v, directions, dim, v.len() / dim, r, o);
        });
    out
}
