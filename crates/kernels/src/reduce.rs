//! Sums in a fixed order: interleaved partial sums that vectorise, and per-block partial
//! sums added in block order, so a result does not depend on which thread ran what.

use rayon::prelude::*;

/// The sum of `f(x)` over `xs` in 16 interleaved partial sums, so that the additions
/// vectorise (a single running sum waits on each addition); the order is fixed, so the
/// result is too.
#[inline(always)]
pub(crate) fn sum_map(xs: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; 16];
    let mut chunks = xs.chunks_exact(16);
    for c in &mut chunks {
        for i in 0..16 {
            acc[i] += f(c[i]);
        }
    }
    let rest: f32 = chunks.remainder().iter().map(|&v| f(v)).sum();
    acc.iter().sum::<f32>() + rest
}

/// The sums of both parts of `f(a_i, b_i)`, as [`sum_map`] adds.
#[inline(always)]
pub(crate) fn sum_pairs(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> (f32, f32)) -> (f32, f32) {
    assert_eq!(a.len(), b.len());
    let (mut s, mut t) = ([0f32; 16], [0f32; 16]);
    let (mut ca, mut cb) = (a.chunks_exact(16), b.chunks_exact(16));
    for (x, y) in (&mut ca).zip(&mut cb) {
        for i in 0..16 {
            let (u, v) = f(x[i], y[i]);
            s[i] += u;
            t[i] += v;
        }
    }
    let (mut rs, mut rt) = (0f32, 0f32);
    for (&x, &y) in ca.remainder().iter().zip(cb.remainder()) {
        let (u, v) = f(x, y);
        rs += u;
        rt += v;
    }
    (s.iter().sum::<f32>() + rs, t.iter().sum::<f32>() + rt)
}

/// Over the rows of `dy` and `xhat` ([rows, d]): (sum of dy * xhat, sum of dy) per column.
/// Fixed blocks of rows, one per thread, summed in block order (the same sums whichever
/// thread ran which block).
pub(crate) fn column_sums(dy: &[f32], xhat: &[f32], rows: usize, d: usize) -> (Vec<f32>, Vec<f32>) {
    let chunk = rows.div_ceil(rayon::current_num_threads().max(1)).max(1);
    let blocks: Vec<(Vec<f32>, Vec<f32>)> = dy
        .par_chunks(chunk * d)
        .zip(xhat.par_chunks(chunk * d))
        .map(|(dy, xh)| {
            let (mut dg, mut db) = (vec![0f32; d], vec![0f32; d]);
            for (dy, xh) in dy.chunks_exact(d).zip(xh.chunks_exact(d)) {
                for i in 0..d {
                    dg[i] += dy[i] * xh[i];
                    db[i] += dy[i];
                }
            }
            (dg, db)
        })
        .collect();
    add_in_order(blocks, [d, d])
}

/// Pairs of partial sums, one per block of work, added in block order (so the totals do
/// not depend on which thread computed which block); zeros of `lens` when there are none.
pub(crate) fn add_in_order(
    blocks: Vec<(Vec<f32>, Vec<f32>)>,
    lens: [usize; 2],
) -> (Vec<f32>, Vec<f32>) {
    let (mut a, mut b) = (vec![0f32; lens[0]], vec![0f32; lens[1]]);
    for (pa, pb) in blocks {
        a.iter_mut().zip(&pa).for_each(|(s, v)| *s += v);
        b.iter_mut().zip(&pb).for_each(|(s, v)| *s += v);
    }
    (a, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_interleaved_sums_equal_plain_sums() {
        // Lengths around the 16-lane blocks; values whose f32 sums are exact (multiples
        // of 1/8 below 2^20), so any order must give the f64 sum.
        for len in [0, 1, 15, 16, 17, 33, 100] {
            let a: Vec<f32> = (0..len)
                .map(|i| ((i * 37 % 23) as f32 - 11.0) / 8.0)
                .collect();
            let b: Vec<f32> = (0..len).map(|i| ((i * 11 % 7) as f32) / 2.0).collect();
            let plain = |f: &dyn Fn(usize) -> f64| (0..len).map(f).sum::<f64>();
            assert_eq!(sum_map(&a, |v| v) as f64, plain(&|i| a[i] as f64));
            assert_eq!(
                sum_map(&a, |v| 2.0 * v) as f64,
                plain(&|i| 2.0 * a[i] as f64)
            );
            let (s, t) = sum_pairs(&a, &b, |x, y| (x + y, x * y));
            assert_eq!(s as f64, plain(&|i| (a[i] + b[i]) as f64));
            assert_eq!(t as f64, plain(&|i| (a[i] * b[i]) as f64));
        }
    }
}
