//! Scores of a few queries against an IVF cell, the cell laid out once, at build time, in
//! the order the kernel reads it: blocks of [`LANES`] vectors, dimension-major inside a
//! block (`block[d * LANES + lane]` is dimension `d` of the block's vector `lane`). A
//! matrix product would pack the cell again at every call (a profile of the sgemm version
//! spent a third of its time packing), and dot products one pair at a time would end each
//! pair with a horizontal sum; here each lane of a register is one vector's running sum.

/// Vectors per block: one AVX register of f32.
pub const LANES: usize = 8;

/// Queries scored together by [`scores`].
pub const QUERY_TILE: usize = 6;

/// `out[i * w + j] = queries[i] . v_j` for up to [`QUERY_TILE`] queries and the `w =
/// blocks.len() / dim` (padded) vectors of `blocks`.
pub fn scores(queries: &[&[f32]], blocks: &[f32], dim: usize, out: &mut [f32]) {
    assert!(queries.len() <= QUERY_TILE && queries.iter().all(|q| q.len() == dim));
    assert!(blocks.len().is_multiple_of(LANES * dim));
    assert!(out.len() >= queries.len() * (blocks.len() / dim.max(1)));
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has AVX2 and FMA (checked just above).
            unsafe { scores_fma(queries, blocks, dim, out) };
            return;
        }
    }
    scores_portable(queries, blocks, dim, out);
}

fn scores_portable(queries: &[&[f32]], blocks: &[f32], dim: usize, out: &mut [f32]) {
    let w = blocks.len() / dim;
    for (b, block) in blocks.chunks_exact(LANES * dim).enumerate() {
        for (i, q) in queries.iter().enumerate() {
            let mut acc = [0f32; LANES];
            for (d, &x) in q.iter().enumerate() {
                for (a, &v) in acc.iter_mut().zip(&block[d * LANES..(d + 1) * LANES]) {
                    *a = x.mul_add(v, *a);
                }
            }
            out[i * w + b * LANES..i * w + (b + 1) * LANES].copy_from_slice(&acc);
        }
    }
}

/// Two blocks (16 vectors) against 6 queries: 12 accumulators, each dimension one load of
/// each block and a broadcast of each query's value, 12 FMAs.
///
/// # Safety
/// The CPU has AVX2 and FMA; [`scores`]'s assertions hold (at most [`QUERY_TILE`] queries
/// of `dim` values, whole blocks, room in `out` for every query's row).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn scores_fma(queries: &[&[f32]], blocks: &[f32], dim: usize, out: &mut [f32]) {
    use std::arch::x86_64::*;
    const Q: usize = QUERY_TILE;
    let nq = queries.len();
    if nq == 0 {
        return;
    }
    let w = blocks.len() / dim;
    let nblocks = w / LANES;
    // Fewer queries than a tile: the last one repeated, its extra sums not written.
    let q: [*const f32; Q] = std::array::from_fn(|i| queries[i.min(nq - 1)].as_ptr());
    let block = |b: usize| blocks.as_ptr().add(b * LANES * dim);
    let mut b = 0;
    while b + 2 <= nblocks {
        let (p0, p1) = (block(b), block(b + 1));
        let mut acc = [_mm256_setzero_ps(); 2 * Q];
        for d in 0..dim {
            let x0 = _mm256_loadu_ps(p0.add(d * LANES));
            let x1 = _mm256_loadu_ps(p1.add(d * LANES));
            for i in 0..Q {
                let a = _mm256_broadcast_ss(&*q[i].add(d));
                acc[2 * i] = _mm256_fmadd_ps(a, x0, acc[2 * i]);
                acc[2 * i + 1] = _mm256_fmadd_ps(a, x1, acc[2 * i + 1]);
            }
        }
        for i in 0..nq {
            let o = out.as_mut_ptr().add(i * w + b * LANES);
            _mm256_storeu_ps(o, acc[2 * i]);
            _mm256_storeu_ps(o.add(LANES), acc[2 * i + 1]);
        }
        b += 2;
    }
    if b < nblocks {
        let p0 = block(b);
        let mut acc = [_mm256_setzero_ps(); Q];
        for d in 0..dim {
            let x0 = _mm256_loadu_ps(p0.add(d * LANES));
            for (i, a) in acc.iter_mut().enumerate() {
                *a = _mm256_fmadd_ps(_mm256_broadcast_ss(&*q[i].add(d)), x0, *a);
            }
        }
        for (i, a) in acc.iter().enumerate().take(nq) {
            _mm256_storeu_ps(out.as_mut_ptr().add(i * w + b * LANES), *a);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` vectors (row-major) in blocks of LANES, zero-padded.
    fn blocked(v: &[f32], dim: usize) -> Vec<f32> {
        let n = v.len() / dim;
        let mut out = vec![0f32; n.div_ceil(LANES) * LANES * dim];
        for (e, row) in v.chunks_exact(dim).enumerate() {
            for (d, &x) in row.iter().enumerate() {
                out[(e / LANES) * LANES * dim + d * LANES + e % LANES] = x;
            }
        }
        out
    }

    #[test]
    fn tiles_and_remainders_equal_plain_dot_products() {
        // 29 vectors: three full blocks (one pair and a single) and a padded one; small
        // integers, so every order of summation gives the same exact value.
        let (dim, n) = (12, 29);
        let v: Vec<f32> = (0..n * dim).map(|i| ((i * 37) % 17) as f32 - 8.0).collect();
        let q: Vec<Vec<f32>> = (0..QUERY_TILE)
            .map(|s| {
                (0..dim)
                    .map(|i| ((i * 11 + s * 5) % 13) as f32 - 6.0)
                    .collect()
            })
            .collect();
        let blocks = blocked(&v, dim);
        let w = blocks.len() / dim;
        assert_eq!(w, 32);
        for nq in 1..=QUERY_TILE {
            let refs: Vec<&[f32]> = q[..nq].iter().map(Vec::as_slice).collect();
            for portable in [false, true] {
                let mut out = vec![f32::NAN; nq * w];
                if portable {
                    scores_portable(&refs, &blocks, dim, &mut out);
                } else {
                    scores(&refs, &blocks, dim, &mut out);
                }
                for i in 0..nq {
                    for j in 0..w {
                        let want: f32 = if j < n {
                            q[i].iter().zip(&v[j * dim..]).map(|(a, b)| a * b).sum()
                        } else {
                            0.0 // padding
                        };
                        assert_eq!(
                            out[i * w + j],
                            want,
                            "query {i}, vector {j}, portable {portable}"
                        );
                    }
                }
            }
        }
    }
}
