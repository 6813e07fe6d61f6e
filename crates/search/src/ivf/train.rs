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

/// Centres a point is scored against between the passes that score it against all.
const CANDIDATES: usize = 16;
/// The iterations that score every point against every centre: the first, and one once
/// the centres have made their largest moves (they move most in the first few).
const FULL_PASSES: [usize; 2] = [0, 3];

/// k-means on the unit sphere ([`move_centres`]), every centre serving.
///
/// Lloyd's iterations, except that between full passes ([`FULL_PASSES`]) a point is
/// scored only against the [`CANDIDATES`] centres that were nearest it at the last full
/// pass: after the first iterations the centres move little, and a point's nearest centre
/// is nearly always among them, so most iterations cost a sixteenth of a pass over every
/// centre or less (with at most [`CANDIDATES`] cells they are exactly Lloyd's). An iteration in
/// which no point changed cell ends it. The index measures the cells it gets
/// ([`super::tune`]), so a cell a point missed costs probes, not silent accuracy.
pub(super) fn spherical_kmeans(
    sample: &[f32],
    dim: usize,
    nlist: usize,
    iterations: usize,
    rng: &mut Rng,
) -> Vec<f32> {
    let n = sample.len() / dim;
    let mut centroids = seed_centres(sample, dim, nlist, rng);
    let m = CANDIDATES.min(nlist);
    let mut candidates: Vec<i64> = Vec::new();
    let mut assign = vec![usize::MAX; n];
    for iteration in 0..iterations {
        let next: Vec<usize> = if FULL_PASSES.contains(&iteration) {
            let nn = search(
                Rows { data: sample, dim },
                Rows {
                    data: &centroids,
                    dim,
                },
                m,
                Similarity::Dot,
                None,
                None,
            );
            candidates = nn.index;
            candidates.chunks(m).map(|c| c[0] as usize).collect()
        } else {
            candidates
                .par_chunks(m)
                .zip(sample.par_chunks(dim))
                .map(|(cells, point)| {
                    // Best first, ties to the lower centre (as the full pass).
                    let mut best = (f32::NEG_INFINITY, usize::MAX);
                    for &c in cells {
                        let c = c as usize;
                        let s = crate::dot(point, &centroids[c * dim..(c + 1) * dim]);
                        if s > best.0 || (s == best.0 && c < best.1) {
                            best = (s, c);
                        }
                    }
                    best.1
                })
                .collect()
        };
        let changed = next.iter().zip(&assign).filter(|(a, b)| a != b).count();
        assign = next;
        if changed == 0 {
            break;
        }
        move_centres(sample, dim, &assign, &mut centroids, rng);
    }
    centroids
}

/// The first centres: k-means++ on part of the sample (enough that no group is missing
/// from it).
fn seed_centres(sample: &[f32], dim: usize, nlist: usize, rng: &mut Rng) -> Vec<f32> {
    let seeding = (sample.len() / dim).min((4 * nlist).max(2048));
    kmeans_plus_plus(&sample[..seeding * dim], dim, nlist, rng)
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

/// Plain Lloyd's iterations (every point scored against every centre every time).
#[cfg(test)]
pub(super) fn spherical_kmeans_lloyd(
    sample: &[f32],
    dim: usize,
    nlist: usize,
    iterations: usize,
    rng: &mut Rng,
) -> Vec<f32> {
    let mut centroids = seed_centres(sample, dim, nlist, rng);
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
