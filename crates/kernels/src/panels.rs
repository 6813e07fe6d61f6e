//! `C = A B` on the worker threads with AVX2 + FMA, for the large products: the operands
//! copied into panels (`B` in strips of 16 columns, `A` in strips of 6 rows, each `KC`
//! deep), a 6 x 16 tile of `C` summed in twelve registers. The blocking keeps a strip of
//! `B` in L1 while the strips of a block of `A` stream from L2. `B` is packed once, by all
//! threads, and the blocks of `A`'s rows go to whichever thread is free (gemm, split in
//! blocks, packed `B` again for each). Each element of `C` is summed over `k` in order,
//! `KC` at a time, by one thread at a time, so its value depends neither on the threads'
//! timing nor on their number.

use std::arch::x86_64::*;
use std::cell::RefCell;

/// Rows of a tile: each broadcast from `A`'s panel.
const MR: usize = 6;
/// Columns of a tile: two 8-lane vectors loaded from `B`'s panel.
const NR: usize = 16;
/// Depth of a panel: a strip of `B` (16 x 384 floats, 24 KiB) stays in a 32 KiB L1.
const KC: usize = 384;
/// Rows of `A` packed at a time (72 x 384 floats, 108 KiB, inside a 512 KiB L2).
const MC: usize = 72;
/// Columns of `B` packed at a time.
const NC: usize = 3072;

thread_local! {
    /// The panel of `A` this thread packs (each thread its own rows).
    static A_PANEL: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    /// The panel of `B` a product started on this thread shares with the workers.
    static B_PANEL: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Whether this CPU runs [`par_product`] (AVX2 and FMA).
pub(crate) fn available() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// A row-major view: where it starts and its row and column strides.
#[derive(Clone, Copy)]
pub(crate) struct View {
    pub at: *const f32,
    pub rs: usize,
    pub cs: usize,
}

impl View {
    /// The element `offset` past the start (a method, so that closures take the whole
    /// shareable view rather than its raw pointer).
    fn at(self, offset: usize) -> *const f32 {
        self.at.wrapping_add(offset)
    }
}

// SAFETY: views are only read, while the product that holds them runs.
unsafe impl Send for View {}
unsafe impl Sync for View {}

/// Where the workers write `C`: disjoint tiles of it.
#[derive(Clone, Copy)]
struct Out(*mut f32);

// SAFETY: each tile of `C` is written by one worker (see `par_product`).
unsafe impl Send for Out {}
unsafe impl Sync for Out {}

impl Out {
    /// The element `offset` past the start (a method, so that closures take the whole
    /// shareable wrapper rather than its raw pointer).
    fn at(self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }
}

/// `C = A B` with `A` m x k, `B` k x n and `C` contiguous m x n, on the worker threads:
/// `B` packed once by all of them, then blocks of `MC` rows dealt out to whichever is
/// free; `then(first_row, rows)` on each block of whole rows once it is done, by the
/// thread that computed it (so while it is in that thread's cache).
///
/// # Safety
/// [`available`] is true; every element the views reach lies in an allocation; `c` holds
/// m x n values and nothing else touches them while it runs; m, k and n are at least 1.
pub(crate) unsafe fn par_product(
    m: usize,
    k: usize,
    n: usize,
    a: View,
    b: View,
    c: *mut f32,
    then: &(dyn Fn(usize, usize) + Sync),
) {
    use rayon::prelude::*;
    let out = Out(c);
    // Out of this thread's slot while the product runs (and back after), so that a product
    // started by a task this thread picks up meanwhile finds it empty and packs into a
    // buffer of its own.
    let mut b_panel = B_PANEL.take();
    b_panel.resize(NC.min(n).next_multiple_of(NR) * KC.min(k), 0.0);
    // With one block of columns, a block of rows is done after its last panel of k.
    let rows_done_in_place = n <= NC;
    for jc in (0..n).step_by(NC) {
        let nc = NC.min(n - jc);
        for pc in (0..k).step_by(KC) {
            let kc = KC.min(k - pc);
            b_panel[..nc.next_multiple_of(NR) * kc]
                .par_chunks_mut(NR * kc)
                .enumerate()
                .for_each(|(strip, panel)| pack_b(panel, b, pc, kc, jc + strip * NR, n));
            // Read by every worker from here on: passed as a view (its strides unused).
            let b_panel = View {
                at: b_panel.as_ptr(),
                rs: 0,
                cs: 0,
            };
            let last = pc + kc == k;
            (0..m.div_ceil(MC)).into_par_iter().for_each(|block| {
                let ic = block * MC;
                let mc = MC.min(m - ic);
                let mut a_panel = A_PANEL.take();
                a_panel.resize(MC * KC, 0.0);
                pack_a(&mut a_panel, a, ic, mc, pc, kc, m);
                for jr in (0..nc).step_by(NR) {
                    let cols = NR.min(nc - jr);
                    let strip_b = b_panel.at(jr * kc);
                    for ir in (0..mc).step_by(MR) {
                        let rows = MR.min(mc - ir);
                        let tile = out.at((ic + ir) * n + jc + jr);
                        let strip_a = a_panel.as_ptr().add(ir * kc);
                        tile_6x16(kc, strip_a, strip_b, tile, n, pc > 0, rows, cols);
                    }
                }
                A_PANEL.set(a_panel);
                if last && rows_done_in_place {
                    then(ic, mc);
                }
            });
        }
    }
    if !rows_done_in_place {
        (0..m.div_ceil(MC))
            .into_par_iter()
            .for_each(|block| then(block * MC, MC.min(m - block * MC)));
    }
    B_PANEL.set(b_panel);
}

/// Columns `c0..c0 + 16` of rows `pc..pc + kc` of `B`, row after row (zeros past the
/// last column).
///
/// # Safety
/// `b` reaches rows `pc..pc + kc` and columns `c0..n` inside its allocation; `panel`
/// holds at least `kc x 16` values.
unsafe fn pack_b(panel: &mut [f32], b: View, pc: usize, kc: usize, c0: usize, n: usize) {
    let width = NR.min(n - c0);
    for (p, row) in panel.chunks_exact_mut(NR).take(kc).enumerate() {
        let src = b.at.add((pc + p) * b.rs + c0 * b.cs);
        if b.cs == 1 && width == NR {
            std::ptr::copy_nonoverlapping(src, row.as_mut_ptr(), NR);
        } else {
            for (j, x) in row.iter_mut().enumerate() {
                *x = if j < width { *src.add(j * b.cs) } else { 0.0 };
            }
        }
    }
}

/// Rows `ic..ic + mc` of columns `pc..pc + kc` of `A`, in strips of 6 rows, column after
/// column (zeros past the last row).
///
/// # Safety
/// `a` reaches rows `ic..m.min(ic + mc)` and columns `pc..pc + kc` inside its allocation;
/// `panel` holds at least `mc` rounded up to 6, times `kc`, values.
unsafe fn pack_a(panel: &mut [f32], a: View, ic: usize, mc: usize, pc: usize, kc: usize, m: usize) {
    for strip in 0..mc.div_ceil(MR) {
        let dst = panel.as_mut_ptr().add(strip * MR * kc);
        let r0 = ic + strip * MR;
        let height = MR.min(m - r0);
        if a.cs == 1 && height == MR {
            // Rows contiguous: 8 values of each row at a time, turned into 8 columns.
            let rows: [*const f32; MR] = std::array::from_fn(|i| a.at.add((r0 + i) * a.rs + pc));
            let mut p = 0;
            while p + 8 <= kc {
                transpose_6x8(rows.map(|r| r.add(p)), dst.add(p * MR));
                p += 8;
            }
            for p in p..kc {
                for (i, row) in rows.iter().enumerate() {
                    *dst.add(p * MR + i) = *row.add(p);
                }
            }
        } else if a.cs == 1 {
            for i in 0..MR {
                // Past the last row the pointer is never read.
                let src = a.at.wrapping_add((r0 + i) * a.rs + pc);
                for p in 0..kc {
                    *dst.add(p * MR + i) = if i < height { *src.add(p) } else { 0.0 };
                }
            }
        } else {
            for p in 0..kc {
                let src = a.at.add(r0 * a.rs + (pc + p) * a.cs);
                for i in 0..MR {
                    *dst.add(p * MR + i) = if i < height { *src.add(i * a.rs) } else { 0.0 };
                }
            }
        }
    }
}

/// The columns of an 8 x 8 block given by its rows: pairs, then quads, then halves.
#[target_feature(enable = "avx2")]
fn transpose_8x8(r: [__m256; 8]) -> [__m256; 8] {
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let q0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let q1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let q2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let q3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let q4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let q5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let q6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let q7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    [
        _mm256_permute2f128_ps::<0x20>(q0, q4),
        _mm256_permute2f128_ps::<0x20>(q1, q5),
        _mm256_permute2f128_ps::<0x20>(q2, q6),
        _mm256_permute2f128_ps::<0x20>(q3, q7),
        _mm256_permute2f128_ps::<0x31>(q0, q4),
        _mm256_permute2f128_ps::<0x31>(q1, q5),
        _mm256_permute2f128_ps::<0x31>(q2, q6),
        _mm256_permute2f128_ps::<0x31>(q3, q7),
    ]
}

/// Eight values from each of six rows, written column after column (48 values at `dst`).
///
/// # Safety
/// The CPU has AVX2; each of `rows` points at eight readable values, `dst` at 48
/// writable ones no other thread touches.
#[target_feature(enable = "avx2")]
unsafe fn transpose_6x8(rows: [*const f32; MR], dst: *mut f32) {
    let zero = _mm256_setzero_ps();
    let r = std::array::from_fn(|i| {
        if i < MR {
            _mm256_loadu_ps(rows[i])
        } else {
            zero
        }
    });
    // Each column's first six lanes; the last two would spill past the 48 values.
    let six = _mm256_setr_epi32(-1, -1, -1, -1, -1, -1, 0, 0);
    for (p, column) in transpose_8x8(r).iter().enumerate() {
        _mm256_maskstore_ps(dst.add(p * MR), six, *column);
    }
}

/// `C[i, j] (=|+=) sum_p a[p, i] b[p, j]` over a `rows x cols` corner of a 6 x 16 tile,
/// from panels `kc` deep.
///
/// # Safety
/// The CPU has AVX2 and FMA; the panels hold `kc` rows of 6 (`a`) and 16 (`b`) values;
/// `rows x cols` values of `C` from its pointer, `rsc` apart, lie in an allocation no
/// other thread touches while it runs.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_6x16(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    add: bool,
    rows: usize,
    cols: usize,
) {
    // The tile's rows are read or written once at the end: fetch them now, while the
    // products run, rather than stall on them then.
    for i in 0..rows {
        _mm_prefetch(c.add(i * rsc) as *const i8, _MM_HINT_T0);
        _mm_prefetch(c.add(i * rsc + NR - 1) as *const i8, _MM_HINT_T0);
    }
    let mut acc = [[_mm256_setzero_ps(); 2]; MR];
    for p in 0..kc {
        let b0 = _mm256_loadu_ps(b.add(p * NR));
        let b1 = _mm256_loadu_ps(b.add(p * NR + 8));
        for (i, row) in acc.iter_mut().enumerate() {
            let x = _mm256_broadcast_ss(&*a.add(p * MR + i));
            row[0] = _mm256_fmadd_ps(x, b0, row[0]);
            row[1] = _mm256_fmadd_ps(x, b1, row[1]);
        }
    }
    if rows == MR && cols == NR {
        for (i, row) in acc.iter().enumerate() {
            let dst = c.add(i * rsc);
            let mut lo = row[0];
            let mut hi = row[1];
            if add {
                lo = _mm256_add_ps(lo, _mm256_loadu_ps(dst));
                hi = _mm256_add_ps(hi, _mm256_loadu_ps(dst.add(8)));
            }
            _mm256_storeu_ps(dst, lo);
            _mm256_storeu_ps(dst.add(8), hi);
        }
    } else {
        let mut tile = [0f32; MR * NR];
        for (i, row) in acc.iter().enumerate() {
            _mm256_storeu_ps(tile.as_mut_ptr().add(i * NR), row[0]);
            _mm256_storeu_ps(tile.as_mut_ptr().add(i * NR + 8), row[1]);
        }
        for i in 0..rows {
            for j in 0..cols {
                let dst = c.add(i * rsc + j);
                let value = tile[i * NR + j];
                *dst = if add { *dst + value } else { value };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::gemm::tests::{reference, values};
    use super::*;
    use std::sync::Mutex;

    #[test]
    fn a_product_over_many_panels_equals_its_sums_and_hands_each_row_on_once() {
        assert!(available(), "these tests need AVX2 and FMA");
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        // Edges in every direction, more than one panel deep (k > KC), more than one block
        // of columns (n > NC), views transposed on either side.
        for &(m, k, n, a_t, b_t) in &[
            (1, 1, 1, false, false),
            (13, 7, 21, false, false),
            (77, 390, 33, true, false),
            (150, 800, 17, false, true),
            (7, 5, NC + 20, true, true),
        ] {
            let (a, b) = (values(m * k, 1), values(k * n, 2));
            let (rsa, csa) = if a_t { (1, m) } else { (k, 1) };
            let (rsb, csb) = if b_t { (1, k) } else { (n, 1) };
            let want = reference(m, k, n, (&a, (rsa, csa)), (&b, (rsb, csb)));
            let mut c = vec![f32::NAN; m * n];
            let handed = Mutex::new(vec![0usize; m]);
            let then = |first: usize, rows: usize| {
                handed.lock().unwrap()[first..first + rows]
                    .iter_mut()
                    .for_each(|h| *h += 1);
            };
            let view = |at: &[f32], rs, cs| View {
                at: at.as_ptr(),
                rs,
                cs,
            };
            // SAFETY: this CPU has AVX2 and FMA (asserted), the views lie inside `a` and `b`.
            pool.install(|| unsafe {
                par_product(
                    m,
                    k,
                    n,
                    view(&a, rsa, csa),
                    view(&b, rsb, csb),
                    c.as_mut_ptr(),
                    &then,
                )
            });
            for (i, (got, want)) in c.iter().zip(&want).enumerate() {
                assert!(
                    (*got as f64 - want).abs() <= 1e-5 * k as f64,
                    "{m}x{k}x{n} at {i}: {got} vs {want}"
                );
            }
            assert!(
                handed.into_inner().unwrap().iter().all(|&h| h == 1),
                "{m}x{k}x{n}"
            );
        }
    }
}
