//! Scores of a few queries against a run of database vectors without a matrix
//! product's packing: an IVF cell is scanned by the queries that probe it, a few hundred
//! at most, and packing the cell for every call cost more than the products (a profile
//! of the sgemm version spent a third of its time packing).

/// Queries scored together by [`scores`].
pub const QUERY_TILE: usize = 6;

/// `out[i * n + j] = queries[i] . vectors[j]` for up to [`QUERY_TILE`] queries and the
/// `n` rows of `vectors` (row-major, `dim` wide).
pub fn scores(queries: &[&[f32]], vectors: &[f32], dim: usize, out: &mut [f32]) {
    assert!(queries.len() <= QUERY_TILE && queries.iter().all(|q| q.len() == dim));
    #[cfg(target_arch = "x86_64")]
    {
        if dim.is_multiple_of(8)
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has AVX2 and FMA (checked just above).
            unsafe { scores_fma(queries, vectors, dim, out) };
            return;
        }
    }
    scores_portable(queries, vectors, dim, out);
}

fn scores_portable(queries: &[&[f32]], vectors: &[f32], dim: usize, out: &mut [f32]) {
    let n = vectors.len() / dim;
    for (i, q) in queries.iter().enumerate() {
        for (j, v) in vectors.chunks_exact(dim).enumerate() {
            out[i * n + j] = crate::dot(q, v);
        }
    }
}

/// Tiles of 6 queries x 2 vectors: 12 sums of eight lanes in registers, and a cell's
/// vectors streamed once per 6 queries (a cell is a few hundred kilobytes: from L2).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn scores_fma(queries: &[&[f32]], vectors: &[f32], dim: usize, out: &mut [f32]) {
    use std::arch::x86_64::*;
    const Q: usize = QUERY_TILE;
    const V: usize = 2;
    let n = vectors.len() / dim;
    let hsum = |v: __m256| -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    };
    // Fewer queries than a tile: the last one repeated, its extra sums not written.
    let nq = queries.len();
    if nq == 0 {
        return;
    }
    let q: [*const f32; Q] = std::array::from_fn(|i| queries[i.min(nq - 1)].as_ptr());
    let mut j = 0;
    while j + V <= n {
        let v = vectors.as_ptr().add(j * dim);
        let mut acc = [_mm256_setzero_ps(); Q * V];
        let mut d = 0;
        while d < dim {
            let x = [_mm256_loadu_ps(v.add(d)), _mm256_loadu_ps(v.add(dim + d))];
            for i in 0..Q {
                let a = _mm256_loadu_ps(q[i].add(d));
                for b in 0..V {
                    acc[i * V + b] = _mm256_fmadd_ps(a, x[b], acc[i * V + b]);
                }
            }
            d += 8;
        }
        for i in 0..nq {
            for b in 0..V {
                out[i * n + j + b] = hsum(acc[i * V + b]);
            }
        }
        j += V;
    }
    for j in j..n {
        let v = &vectors[j * dim..(j + 1) * dim];
        for (i, q) in queries.iter().enumerate() {
            out[i * n + j] = crate::dot(q, v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiles_and_remainders_equal_plain_dot_products() {
        let dim = 24;
        let v: Vec<f32> = (0..11 * dim)
            .map(|i| ((i * 37) % 17) as f32 - 8.0)
            .collect();
        let q: Vec<Vec<f32>> = (0..QUERY_TILE)
            .map(|s| {
                (0..dim)
                    .map(|i| ((i * 11 + s * 5) % 13) as f32 - 6.0)
                    .collect()
            })
            .collect();
        for nq in 1..=QUERY_TILE {
            let refs: Vec<&[f32]> = q[..nq].iter().map(Vec::as_slice).collect();
            let mut out = vec![f32::NAN; nq * 11];
            scores(&refs, &v, dim, &mut out);
            for i in 0..nq {
                for j in 0..11 {
                    let want: f32 = q[i].iter().zip(&v[j * dim..]).map(|(a, b)| a * b).sum();
                    assert_eq!(out[i * 11 + j], want, "query {i}, vector {j}");
                }
            }
        }
    }
}
