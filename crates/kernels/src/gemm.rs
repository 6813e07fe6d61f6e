//! Matrix products on strided row-major views: one thread ([`matmul`], the `gemm` crate)
//! or the worker threads ([`par_matmul`]: the large products through [`super::panels`]
//! where the CPU has AVX2 and FMA, the others in blocks for gemm); each output element is
//! summed by one thread at a time in a fixed order, so a result does not depend on the
//! threads' timing.

use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

/// gemm's one process-wide setting, made by [`crate::setup`] before the first product: it
/// packs the operand its microkernel broadcasts from (for a row-major output, the left
/// one: a linear layer's input, an attention's queries) in every product of more than 16
/// output columns. By default it packed it only past 2048 columns and otherwise broadcast
/// each value from its own row, a stride apart. The packing copies values, so the same
/// bits without it; a ViT-S step took 0.94 of the time (median of 9 alternating pairs of
/// runs; ResNet-50 unchanged, docs/results/train-speed.md).
pub(crate) fn pack_every_operand() {
    gemm::set_rhs_packing_threshold(1);
}

/// Floating-point operations of every product since the process began (2 m k n each).
static PRODUCT_FLOPS: AtomicU64 = AtomicU64::new(0);

/// Adds a product's `2 m k n` to [`product_flops`].
fn count_product(m: usize, k: usize, n: usize) {
    PRODUCT_FLOPS.fetch_add(2 * (m * k * n) as u64, Ordering::Relaxed);
}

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
    count_product(m, k, n);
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
/// `threads` threads, by the path of the kernels' products (one thread: gemm; more: the
/// split of [`par_matmul`] on a pool of that many): the step bench's measure of the
/// machine's sgemm peak.
pub fn sgemm(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], c: &mut [f32], threads: usize) {
    if threads <= 1 {
        let views = [(a, (k, 1)), (b, (n, 1))];
        return product(m, k, n, 1.0, views, c, n, Product::Overwrite, 1);
    }
    if threads == rayon::current_num_threads() {
        return par_matmul(m, k, n, a, (k, 1), b, (n, 1), c);
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build();
    let pool = pool.expect("a thread pool for the product");
    pool.install(|| par_matmul(m, k, n, a, (k, 1), b, (n, 1), c));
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
    let views = [(a.as_ptr(), (rsa, csa)), (b.as_ptr(), (rsb, csb))];
    // SAFETY: the assertions above keep every element read or written inside the slices;
    // `c` is borrowed mutably, so nothing else aliases it.
    unsafe { product_at(m, k, n, alpha, views, c.as_mut_ptr(), rsc, into, threads) }
}

/// The `gemm` call behind every product, on raw views.
///
/// # Safety
/// Every element the views reach (`(m - 1) rs + (k - 1) cs` past `a`, likewise `b`, and
/// `(m - 1) rsc + n - 1` past `c`) lies in an allocation, and no other thread reads or
/// writes the elements of `c` it reaches while it runs.
#[allow(clippy::too_many_arguments)]
unsafe fn product_at(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    [(a, (rsa, csa)), (b, (rsb, csb))]: [(*const f32, (usize, usize)); 2],
    c: *mut f32,
    rsc: usize,
    into: Product,
    threads: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if into == Product::Overwrite {
            (0..m).for_each(|i| std::ptr::write_bytes(c.add(i * rsc), 0, n));
        }
        return;
    }
    gemm::gemm(
        m,
        n,
        k,
        c,
        1,
        rsc as isize,
        into == Product::Add,
        a,
        csa as isize,
        rsa as isize,
        b,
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

/// Products of at least this many multiply-adds on more than one thread go through
/// [`super::panels`]: `B` packed once for all threads, blocks of rows dealt out. Smaller
/// ones (a small ViT's, about 8 million) ran 7 to 10 % slower that way than split in
/// blocks for gemm, two parallel rounds per panel costing more than they save.
const PANELS_FROM: usize = 1 << 25;

/// Whether a product goes through [`super::panels`] (x86-64 with AVX2 and FMA).
fn by_panels(m: usize, k: usize, n: usize, threads: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    return threads > 1 && m * k * n >= PANELS_FROM && super::panels::available();
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// [`par_matmul_then`] through [`super::panels`]: `m`, `k` and `n` are at least 1 and `c`
/// holds m x n values.
#[allow(clippy::too_many_arguments)]
#[cfg(target_arch = "x86_64")]
fn panel_product(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &[f32],
    (rsb, csb): (usize, usize),
    c: &mut [f32],
    then: impl Fn(&mut [f32]) + Sync,
) {
    use super::panels::{par_product, View};
    assert!((m - 1) * rsa + (k - 1) * csa < a.len());
    assert!((k - 1) * rsb + (n - 1) * csb < b.len());
    assert!(m * n <= c.len());
    count_product(m, k, n);
    let out = SharedOut(c.as_mut_ptr());
    let rows_done = |first: usize, rows: usize| {
        // SAFETY: `par_product` hands each block of rows on once, after its last write,
        // and no other thread touches them then.
        then(unsafe { std::slice::from_raw_parts_mut(out.at(first * n), rows * n) })
    };
    let a = View {
        at: a.as_ptr(),
        rs: rsa,
        cs: csa,
    };
    let b = View {
        at: b.as_ptr(),
        rs: rsb,
        cs: csb,
    };
    // SAFETY: this CPU has AVX2 and FMA (`by_panels`); the views' last elements lie in `a`
    // and `b` by the assertions above; `c` is borrowed mutably and holds m x n values.
    unsafe { par_product(m, k, n, a, b, c.as_mut_ptr(), &rows_done) }
}

/// A pointer that worker threads may share: each writes its own columns through it.
#[derive(Clone, Copy)]
struct SharedOut(*mut f32);

impl SharedOut {
    /// The element `offset` past the start (a method, so that closures take the whole
    /// shareable wrapper rather than its raw pointer).
    fn at(self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }
}

// SAFETY: the column blocks written through it are disjoint (see `par_matmul`).
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

/// [`matmul`] into a contiguous `m x n` output on all the worker threads: split in
/// blocks of its rows, or of its columns where it has as many columns as rows, so that
/// the operand each block reads whole (and packs again) is the smaller one (a weight
/// gradient `x^T dy` with more outputs than inputs packed `dy` once per row block: 21 %
/// of its time outside the microkernel split by rows, 12 % by columns, for ViT-S's fc1);
/// too few rows or columns for that, gemm's own threading. Either way each output element
/// is summed by one thread.
#[allow(clippy::too_many_arguments)]
pub(crate) fn par_matmul(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    strides_a: (usize, usize),
    b: &[f32],
    (rsb, csb): (usize, usize),
    c: &mut [f32],
) {
    let threads = rayon::current_num_threads();
    let c = &mut c[..m * n];
    // The large products go through the panels, which `par_matmul_then` chooses.
    if by_panels(m, k, n, threads) || n < m || threads == 1 || m * k * n < 1 << 18 {
        return par_matmul_then(m, k, n, a, strides_a, b, (rsb, csb), c, |_| {});
    }
    // A few column blocks per thread, whole vectors of the microkernel wide.
    let cols = n.div_ceil(2 * threads).next_multiple_of(16);
    if cols >= n {
        let views = [(a, strides_a), (b, (rsb, csb))];
        return product(m, k, n, 1.0, views, c, n, Product::Overwrite, threads);
    }
    // The same checks as `uncounted_product`'s, once for all the blocks (m, k and n are
    // at least 1 here, and `c` holds m x n values).
    assert!((m - 1) * strides_a.0 + (k - 1) * strides_a.1 < a.len());
    assert!((k - 1) * rsb + (n - 1) * csb < b.len());
    count_product(m, k, n);
    let out = SharedOut(c.as_mut_ptr());
    (0..n.div_ceil(cols)).into_par_iter().for_each(|block| {
        let first = block * cols;
        let width = cols.min(n - first);
        let views = [
            (a.as_ptr(), strides_a),
            (b[first * csb..].as_ptr(), (rsb, csb)),
        ];
        // SAFETY: this block writes the columns `first..first + width` of the m rows of
        // `c` (which holds m x n values), no other block's; `b`'s view of those columns
        // starts at column `first`, inside `b` by the assertion above.
        unsafe {
            product_at(
                m,
                k,
                width,
                1.0,
                views,
                out.at(first),
                n,
                Product::Overwrite,
                1,
            )
        }
    });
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
    #[cfg(target_arch = "x86_64")]
    if by_panels(m, k, n, threads) {
        return panel_product(m, k, n, a, (rsa, csa), b, strides_b, c, then);
    }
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

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// `A B` summed in f64 from views given by (row, column) strides.
    pub(crate) fn reference(
        m: usize,
        k: usize,
        n: usize,
        a: (&[f32], (usize, usize)),
        b: (&[f32], (usize, usize)),
    ) -> Vec<f64> {
        let at = |i: usize, p: usize| a.0[i * a.1 .0 + p * a.1 .1] as f64;
        let bt = |p: usize, j: usize| b.0[p * b.1 .0 + j * b.1 .1] as f64;
        (0..m * n)
            .map(|e| (0..k).map(|p| at(e / n, p) * bt(p, e % n)).sum())
            .collect()
    }

    /// `len` values between -1.4 and 1.5, a different run for each `seed`.
    pub(crate) fn values(len: usize, seed: usize) -> Vec<f32> {
        (0..len)
            .map(|i| (((i * 37 + seed * 11) % 23) as f32 - 11.0) / 8.0)
            .collect()
    }

    #[test]
    fn products_have_gemm_pack_the_operand_it_broadcasts_from() {
        let mut c = [0f32; 4];
        matmul(
            2,
            2,
            2,
            1.0,
            &[1.0; 4],
            (2, 1),
            &[1.0; 4],
            (2, 1),
            &mut c,
            2,
        );
        assert_eq!(c, [2.0; 4]);
        crate::setup();
        assert_eq!(gemm::get_rhs_packing_threshold(), 1);
    }

    #[test]
    fn a_product_split_by_rows_or_by_columns_equals_its_sums() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        // More columns than rows (split by columns, the last block narrower), more rows
        // than columns (by rows), and a weight gradient's view of a transposed input.
        for (m, k, n, transposed) in [
            (40, 70, 150, false),
            (150, 70, 40, false),
            (48, 90, 200, true),
        ] {
            let a = values(m * k, 1);
            let b = values(k * n, 2);
            let strides_a = if transposed { (1, m) } else { (k, 1) };
            let mut c = vec![f32::NAN; m * n];
            pool.install(|| par_matmul(m, k, n, &a, strides_a, &b, (n, 1), &mut c));
            let expected = reference(m, k, n, (&a, strides_a), (&b, (n, 1)));
            for (e, (got, want)) in c.iter().zip(&expected).enumerate() {
                let (i, j) = (e / n, e % n);
                assert!(
                    (*got as f64 - want).abs() <= 1e-4 * (1.0 + want.abs()),
                    "{m}x{k}x{n} at ({i}, {j}): {got} against {want}"
                );
            }
        }
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn a_large_product_is_the_same_on_two_or_three_threads_and_hands_each_row_on() {
        assert!(
            super::super::panels::available(),
            "this test needs AVX2 and FMA"
        );
        // Just over 2^25 multiply-adds, the least that goes through the panels; a
        // transposed input, as a weight gradient's; the rows end mid-tile and mid-block.
        let (m, k, n) = (261, 512, 253);
        assert!(by_panels(m, k, n, 2) && !by_panels(m, k, n, 1) && !by_panels(256, 512, 255, 2));
        let (a, b) = (values(m * k, 1), values(k * n, 2));
        let want = reference(m, k, n, (&a, (1, m)), (&b, (n, 1)));
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut c = vec![f32::NAN; m * n];
            // `then` adds one to each element of the rows it is given.
            let add_one = |rows: &mut [f32]| rows.iter_mut().for_each(|x| *x += 1.0);
            pool.install(|| par_matmul_then(m, k, n, &a, (1, m), &b, (n, 1), &mut c, add_one));
            c
        };
        let two = run(2);
        for (e, (got, want)) in two.iter().zip(&want).enumerate() {
            assert!(
                (*got as f64 - 1.0 - want).abs() <= 1e-4 * (1.0 + want.abs()),
                "at ({}, {}): {got} against {want} + 1",
                e / n,
                e % n
            );
        }
        assert!(two
            .iter()
            .zip(run(3))
            .all(|(x, y)| x.to_bits() == y.to_bits()));
    }
}
