//! The convolution's backward: the weight gradient summed over images in fixed groups,
//! the input gradient folded back.

use super::super::cpu::{contiguous_f32, flex, written_whole, Values};
use super::super::gemm::{matmul, par_matmul, product, Product};
use super::super::reduce::{add_in_order, sum_map};
use super::geometry::ConvGeometry;
use super::with_scratch;
use crate::CpuBackend;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::tensor::Shape;
use rayon::prelude::*;

#[derive(Debug, Clone)]
pub(crate) struct ConvState {
    pub(crate) x: Values,
    pub(crate) w: Values,
    pub(crate) n: usize,
    pub(crate) cout: usize,
    pub(crate) geometry: ConvGeometry,
}

/// The backward of a convolution with `N` parents: input, weight, and bias where `N` is 3.
#[derive(Debug)]
pub(crate) struct ConvBackward<const N: usize>;

impl ConvState {
    /// The gradients of input (when `want_x`; else empty), weight and bias (when `want_b`;
    /// else empty: ResNet's convolutions have none, and the bias's sums are a pass over
    /// `dy`)
    /// from the output's, `dy`.
    fn gradients(&self, dy: &[f32], want_x: bool, want_b: bool) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (s, g) = (self, self.geometry);
        if g.batched(s.cout) {
            return s.gradients_batched(dy, want_x, want_b);
        }
        let (k, p, cout, image) = (g.k(), g.p(), s.cout, g.cin * g.h * g.w);
        let bias_len = if want_b { cout } else { 0 };
        // Per image: dW += dy_b cols_b^T, dcols = W^T dy_b folded into dx_b (only when the
        // input wants a gradient). The images go in fixed groups, one per thread, each
        // with its own weight gradient, summed in group order: the sums do not depend on
        // which thread ran which group.
        let per_group = s.n.div_ceil(rayon::current_num_threads().max(1)).max(1);
        let groups = |dx: &mut [f32]| -> Vec<(Vec<f32>, Vec<f32>)> {
            // No input gradient (an encoder's first layer): each group of images gets an
            // empty slice.
            let slices: Vec<&mut [f32]> = if want_x {
                dx.chunks_mut(per_group * image).collect()
            } else {
                (0..s.n.div_ceil(per_group)).map(|_| &mut [][..]).collect()
            };
            slices
                .into_par_iter()
                .enumerate()
                .map(|(group, dxg)| {
                    let (mut dw, mut db) = (vec![0f32; cout * k], vec![0f32; bias_len]);
                    let unfolded = if g.is_pointwise() { 0 } else { k * p };
                    with_scratch([unfolded, unfolded], |[cols, dcols]| {
                        let images =
                            (group * per_group..((group + 1) * per_group).min(s.n)).enumerate();
                        for (i, b) in images {
                            let xb = &s.x[b * image..(b + 1) * image];
                            let dyb = &dy[b * cout * p..(b + 1) * cout * p];
                            let colsb: &[f32] = if g.is_pointwise() {
                                xb
                            } else {
                                g.unfold(xb, cols, p, 0..g.cin);
                                cols
                            };
                            let views = [(dyb, (p, 1)), (colsb, (1, p))];
                            product(cout, p, k, 1.0, views, &mut dw, k, Product::Add, 1);
                            for (d, row) in db.iter_mut().zip(dyb.chunks_exact(p)) {
                                *d += sum_map(row, |v| v);
                            }
                            if want_x {
                                let dxb = &mut dxg[i * image..(i + 1) * image];
                                if g.is_pointwise() {
                                    matmul(k, cout, p, 1.0, &s.w, (1, k), dyb, (p, 1), dxb, p);
                                } else {
                                    matmul(k, cout, p, 1.0, &s.w, (1, k), dyb, (p, 1), dcols, p);
                                    g.fold(dcols, p, dxb);
                                }
                            }
                        }
                    });
                    (dw, db)
                })
                .collect()
        };
        let (dx, partials) = if want_x && g.is_pointwise() {
            let mut partials = Vec::new();
            // SAFETY: a pointwise convolution's product overwrites each image's whole
            // input gradient (no fold adds into it).
            let [dx] = unsafe { written_whole([s.n * image], |[dx]| partials = groups(dx)) };
            (dx, partials)
        } else {
            // The fold adds into zeros; no buffer without an input gradient.
            let mut dx = vec![0f32; if want_x { s.n * image } else { 0 }];
            let partials = groups(&mut dx);
            (dx, partials)
        };
        let (dw, db) = add_in_order(partials, [cout * k, bias_len]);
        (dx, dw, db)
    }

    /// [`ConvState::gradients`] with all the images in one product each: `dy` and the
    /// unfolded input with the images side by side, `dW = dy cols^T`, `dcols = W^T dy`
    /// (in the columns' buffer, which `dW` no longer needs) folded back per image.
    fn gradients_batched(
        &self,
        dy: &[f32],
        want_x: bool,
        want_b: bool,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (s, g) = (self, self.geometry);
        let (k, p, cout, image, n) = (g.k(), g.p(), s.cout, g.cin * g.h * g.w, s.n);
        let ld = n * p;
        let mut dx = vec![0f32; if want_x { n * image } else { 0 }];
        let mut dw = vec![0f32; cout * k];
        let db = with_scratch([cout * ld, k * ld], |[dys, cols]| {
            let sums: Vec<f32> = dys
                .par_chunks_mut(ld)
                .enumerate()
                .map(|(co, row)| {
                    for (b, seg) in row.chunks_exact_mut(p).enumerate() {
                        seg.copy_from_slice(&dy[(b * cout + co) * p..][..p]);
                    }
                    // The bias's gradient while the row is in cache.
                    if want_b {
                        sum_map(row, |v| v)
                    } else {
                        0.0
                    }
                })
                .collect();
            let db = if want_b { sums } else { Vec::new() };
            g.unfold_batch(&s.x, n, cols);
            par_matmul(cout, ld, k, dys, (ld, 1), cols, (1, ld), &mut dw);
            if want_x {
                par_matmul(k, cout, ld, &s.w, (1, k), dys, (ld, 1), cols);
                let cols = &*cols;
                dx.par_chunks_mut(image)
                    .enumerate()
                    .for_each(|(b, dxb)| g.fold(&cols[b * p..], ld, dxb));
            }
            db
        });
        (dx, dw, db)
    }
}

impl<const N: usize> Backward<CpuBackend, N> for ConvBackward<N> {
    type State = ConvState;

    fn backward(self, ops: Ops<ConvState, N>, grads: &mut Gradients, _: &mut Checkpointer) {
        let s = ops.state;
        let g = s.geometry;
        let dy = contiguous_f32(&grads.consume::<CpuBackend>(&ops.node));
        let parent = |i: usize| ops.parents.get(i).and_then(|p| p.as_ref().map(|n| n.id));
        let (px, pw, pb) = (parent(0), parent(1), parent(2));
        let (dx, dw, db) = s.gradients(&dy, px.is_some(), pb.is_some());
        if let Some(id) = px {
            grads.register::<CpuBackend>(id, flex(dx, Shape::new([s.n, g.cin, g.h, g.w])));
        }
        if let Some(id) = pw {
            let shape = Shape::new([s.cout, g.cin, g.kh, g.kw]);
            grads.register::<CpuBackend>(id, flex(dw, shape));
        }
        if let Some(id) = pb {
            grads.register::<CpuBackend>(id, flex(db, Shape::new([s.cout])));
        }
    }
}
