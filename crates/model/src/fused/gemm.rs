//! Matrix products through the `gemm` crate on strided row-major views: one thread
//! ([`matmul`]) or the worker threads ([`par_matmul`]); each output element is summed by
//! one thread, so a result does not depend on the threads' timing.

use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

/// Floating-point operations of every product since the process began (2 m k n each).
static PRODUCT_FLOPS: AtomicU64 = AtomicU64::new(0);

/// The floating-point operations of the fused kernels' products so far (2 m k n per
/// product, as PyTorch's FlopCounterMode counts matmuls and convolutions; a bias's
/// gradient, a sum, is not counted): the step bench's count of a step, read before and
/// after it.
pub fn product_flops() -> u64 {
    PRODUCT_FLOPS.load(Ordering::Relaxed)
}

/// `C = alpha * A B` for row-major views given by pointer offsets and row strides
/// (column stride 1), or transposed (`*_t`: the view's rows are the matrix's columns);
/// one thread (the callers split their work over the threads, each output element summed
/// by one call, so the result does not depend on the threads' timing).
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: &[f32],
    strides_a: (usize, usize),
    b: &[f32],
    strides_b: (usize, usize),
    c: &mut [f32],
    rsc: usize,
) {
    let views = [(a, strides_a), (b, strides_b)];
    product(m, k, n, alpha, views, c, rsc, Product::Overwrite, 1);
}

/// How a product meets its destination.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Product {
    Overwrite,
    /// `C += alpha A B`: sums over images without a buffer per image.
    Add,
}

/// `C (=|+=) alpha A B` by the `gemm` crate on `threads` threads (it splits the output in
/// blocks, each summed over all of `k` by one thread): row-major views given by row and
/// column strides.
#[allow(clippy::too_many_arguments)]
pub(crate) fn product(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    [(a, (rsa, csa)), (b, (rsb, csb))]: [(&[f32], (usize, usize)); 2],
    c: &mut [f32],
    rsc: usize,
    into: Product,
    threads: usize,
) {
    let flops = 2 * (m * k * n) as u64;
    PRODUCT_FLOPS.fetch_add(flops, Ordering::Relaxed);
    uncounted_product(
        m,
        k,
        n,
        alpha,
        [(a, (rsa, csa)), (b, (rsb, csb))],
        c,
        rsc,
        into,
        threads,
    );
}

/// `C = A B` of contiguous row-major matrices (`a` m x k, `b` k x n, `c` m x n) on
/// `threads` threads, by the path of the kernels' products: the step bench's measure of
/// the machine's sgemm peak.
pub fn sgemm(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], c: &mut [f32], threads: usize) {
    let views = [(a, (k, 1)), (b, (n, 1))];
    product(m, k, n, 1.0, views, c, n, Product::Overwrite, threads);
}

/// `db[j] = sum_i dy[i, j]` of a contiguous `m x out` gradient, by a product with a row of
/// ones (the order of its sums fixed by gemm), not counted as a product's operations.
pub(crate) fn column_sums(dy: &[f32], m: usize, out: usize) -> Vec<f32> {
    let ones = vec![1f32; m];
    let mut db = vec![0f32; out];
    let views = [(&ones[..], (m, 1)), (dy, (out, 1))];
    uncounted_product(1, m, out, 1.0, views, &mut db, out, Product::Overwrite, 1);
    db
}

#[allow(clippy::too_many_arguments)]
fn uncounted_product(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    [(a, (rsa, csa)), (b, (rsb, csb))]: [(&[f32], (usize, usize)); 2],
    c: &mut [f32],
    rsc: usize,
    into: Product,
    threads: usize,
) {
    // The last element each view reaches lies inside its slice.
    assert!(m == 0 || k == 0 || (m - 1) * rsa + (k - 1) * csa < a.len());
    assert!(k == 0 || n == 0 || (k - 1) * rsb + (n - 1) * csb < b.len());
    assert!(m == 0 || n == 0 || (m - 1) * rsc + n - 1 < c.len());
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if into == Product::Overwrite {
            c.chunks_mut(rsc).take(m).for_each(|r| r[..n].fill(0.0));
        }
        return;
    }
    // SAFETY: the assertions above keep every element gemm reads or writes inside the
    // slices; `c` is borrowed mutably, so nothing else aliases it.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            rsc as isize,
            into == Product::Add,
            a.as_ptr(),
            csa as isize,
            rsa as isize,
            b.as_ptr(),
            csb as isize,
            rsb as isize,
            1.0,
            alpha,
            false,
            false,
            false,
            if threads > 1 {
                gemm::Parallelism::Rayon(threads)
            } else {
                gemm::Parallelism::None
            },
        );
    }
}

/// [`matmul`] into a contiguous `m x n` output on all the worker threads: its rows split
/// across them where there are enough (on these shapes faster than gemm's own threading),
/// else gemm's own threading. Either way each output element is summed by one thread.
#[allow(clippy::too_many_arguments)]
pub(crate) fn par_matmul(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    strides_a: (usize, usize),
    b: &[f32],
    strides_b: (usize, usize),
    c: &mut [f32],
) {
    par_matmul_then(m, k, n, a, strides_a, b, strides_b, c, |_| {});
}

/// [`par_matmul`], then `then` on each block of whole output rows by the thread that
/// computed it, while the block is in its cache (a bias added without a pass of its own
/// and without another round of the worker threads).
#[allow(clippy::too_many_arguments)]
pub(crate) fn par_matmul_then(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &[f32],
    strides_b: (usize, usize),
    c: &mut [f32],
    then: impl Fn(&mut [f32]) + Sync,
) {
    let threads = rayon::current_num_threads();
    let c = &mut c[..m * n];
    if threads == 1 || m < 2 || m * k * n < 1 << 18 {
        matmul(m, k, n, 1.0, a, (rsa, csa), b, strides_b, c, n);
        return then(c);
    }
    // A few row blocks per thread, so that uneven blocks even out.
    let rows = m.div_ceil(2 * threads);
    if rows < 16 {
        let views = [(a, (rsa, csa)), (b, strides_b)];
        product(m, k, n, 1.0, views, c, n, Product::Overwrite, threads);
        return then(c);
    }
    c.par_chunks_mut(rows * n).enumerate().for_each(|(i, c)| {
        let a = &a[i * rows * rsa..];
        matmul(c.len() / n, k, n, 1.0, a, (rsa, csa), b, strides_b, c, n);
        then(c);
    });
}
