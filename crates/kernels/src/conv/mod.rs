//! conv2d: an unfold (im2col) and one product per image, or the batch's columns side by
//! side in one product; the backward in [`backward`], the geometry in [`geometry`].

mod backward;
pub(crate) mod geometry;

use super::cpu::{
    contiguous_f32, cpu_tensor, cpu_values, flex, primitive, record, same, same_ref, written_whole,
};
use super::dispatch::{route, Route};
use super::gemm::{matmul, par_matmul};
use crate::{CpuBackend, CpuTrainBackend as Ad};
use backward::{ConvBackward, ConvState};
use burn::nn::conv::Conv2d;
use burn::tensor::backend::Backend;
use burn::tensor::{Shape, Tensor};
use geometry::{conv_geometry, ConvGeometry};
use rayon::prelude::*;

/// `conv.forward(x)` for `[N, C, H, W]`: on the CPU backends an unfold (im2col) and one
/// sgemm per image, images over the worker threads (or, for few pixels and many weights,
/// the whole batch's columns side by side in one product), and for training a backward
/// of the same shape (the weight gradient summed over images, the input gradient folded
/// back); burn's module elsewhere, and for grouped or dilated convolutions.
pub fn conv2d<B: Backend>(conv: &Conv2d<B>, x: Tensor<B, 4>) -> Tensor<B, 4> {
    let Some(g) = conv_geometry(conv, x.dims()) else {
        return conv.forward(x);
    };
    match route(x) {
        Route::Train(x) => same(fused_conv2d(same_ref(conv), x, g)),
        Route::Infer(x) => {
            let conv: &Conv2d<CpuBackend> = same_ref(conv);
            let n = x.dims()[0];
            let xs = cpu_values(x);
            let ws = cpu_values(conv.weight.val());
            let bias = conv.bias.as_ref().map(|b| cpu_values(b.val()));
            let cout = ws.len() / g.k();
            let y = conv_forward(&xs, &ws, bias.as_deref(), n, cout, g);
            cpu_tensor(y, Shape::new([n, cout, g.ho, g.wo]))
        }
        Route::Burn(x) => conv.forward(x),
    }
}

pub(crate) fn conv_forward(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    n: usize,
    cout: usize,
    g: ConvGeometry,
) -> Vec<f32> {
    let (k, p, image) = (g.k(), g.p(), g.cin * g.h * g.w);
    // SAFETY: both paths write every image's cout x p outputs (a product per image, or
    // rows copied from the batch's product).
    let [y] = unsafe {
        written_whole([n * cout * p], |[y]| {
            if g.batched(cout) {
                let ld = n * p;
                with_scratch([k * ld, cout * ld], |[cols, ys]| {
                    g.unfold_batch(x, n, cols);
                    par_matmul(cout, k, ld, w, (k, 1), cols, (ld, 1), ys);
                    y.par_chunks_mut(cout * p).enumerate().for_each(|(b, y)| {
                        for (co, row) in y.chunks_exact_mut(p).enumerate() {
                            row.copy_from_slice(&ys[co * ld + b * p..][..p]);
                            if let Some(bias) = bias {
                                row.iter_mut().for_each(|v| *v += bias[co]);
                            }
                        }
                    });
                });
                return;
            }
            y.par_chunks_mut(cout * p).enumerate().for_each(|(b, y)| {
                let xb = &x[b * image..(b + 1) * image];
                if g.is_pointwise() {
                    matmul(cout, k, p, 1.0, w, (k, 1), xb, (p, 1), y, p);
                } else {
                    with_scratch([k * p, 0], |[cols, _]| {
                        g.unfold(xb, cols, p, 0..g.cin);
                        matmul(cout, k, p, 1.0, w, (k, 1), cols, (p, 1), y, p);
                    });
                }
                if let Some(bias) = bias {
                    for (row, &bv) in y.chunks_exact_mut(p).zip(bias) {
                        row.iter_mut().for_each(|v| *v += bv);
                    }
                }
            });
        })
    };
    y
}

thread_local! {
    /// Each worker thread's buffers for unfolded columns, kept between calls: a fresh
    /// buffer per image would be zeroed and faulted in each time, and every user
    /// overwrites all it reads (measurements: docs/results/train-speed.md).
    static SCRATCH: std::cell::RefCell<[Vec<f32>; 2]> = const { std::cell::RefCell::new([Vec::new(), Vec::new()]) };
}

/// `f` with two scratch buffers of `lens` (their contents are left from earlier use).
pub(crate) fn with_scratch<R>(lens: [usize; 2], f: impl FnOnce([&mut [f32]; 2]) -> R) -> R {
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut bufs) => {
            let [a, b] = &mut *bufs;
            for (buf, &len) in [&mut *a, &mut *b].into_iter().zip(&lens) {
                if buf.len() < len {
                    buf.resize(len, 0.0);
                }
            }
            f([&mut a[..lens[0]], &mut b[..lens[1]]])
        }
        // Only if a caller nests (none does today): buffers of its own.
        Err(_) => f([&mut vec![0.0; lens[0]][..], &mut vec![0.0; lens[1]][..]]),
    })
}

pub(crate) fn fused_conv2d(conv: &Conv2d<Ad>, x: Tensor<Ad, 4>, g: ConvGeometry) -> Tensor<Ad, 4> {
    let n = x.dims()[0];
    let (x, w) = (primitive(x), primitive(conv.weight.val()));
    let bias = conv.bias.as_ref().map(|b| primitive(b.val()));
    let xs = contiguous_f32(&x.primitive);
    let ws = contiguous_f32(&w.primitive);
    let bs = bias.as_ref().map(|b| contiguous_f32(&b.primitive));
    let cout = ws.len() / g.k();
    let y = conv_forward(&xs, &ws, bs.as_deref(), n, cout, g);
    let out = flex(y, Shape::new([n, cout, g.ho, g.wo]));
    let state = || ConvState {
        x: xs,
        w: ws,
        n,
        cout,
        geometry: g,
    };
    match &bias {
        Some(b) => record(ConvBackward::<3>, [&x, &w, b], out, state),
        None => record(ConvBackward::<2>, [&x, &w], out, state),
    }
}
