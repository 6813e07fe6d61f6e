//! LayerNorm over the last axis, forward and backward in one pass each.

use super::cpu::{
    contiguous_f32, cpu_tensor, cpu_values, flex, overwritable, primitive, record, same, same_ref,
    values_mut, written_whole, Values,
};
use super::dispatch::{route, Route};
use super::reduce::{column_sums, sum_map};
use super::wide::wide;
use crate::{CpuBackend, CpuTrainBackend as Ad};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::nn::LayerNorm;
use burn::tensor::backend::Backend;
use burn::tensor::{Shape, Tensor};
use rayon::prelude::*;
use std::sync::Arc;

wide!(fn normalise_block_wide = normalise_block(
    y: &mut [f32],
    xhat: &mut [f32],
    rstd: &mut [f32],
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f64,
));
wide!(fn backward_block_wide = backward_block(dy: &mut [f32], xhat: &[f32], rstd: &[f32], gamma: &[f32]));

/// `ln.forward(x)` (with `ln`'s epsilon, `eps`), fused on the CPU backends.
pub fn layer_norm<B: Backend, const D: usize>(
    ln: &LayerNorm<B>,
    x: Tensor<B, D>,
    eps: f64,
) -> Tensor<B, D> {
    if ln.beta.is_none() {
        return ln.forward(x);
    }
    match route(x) {
        Route::Train(x) => {
            let ln: &LayerNorm<Ad> = same_ref(ln);
            let beta = ln.beta.as_ref().expect("a shift").val();
            same(fused_layer_norm(x, ln.gamma.val(), beta, eps))
        }
        Route::Infer(x) => {
            let ln: &LayerNorm<CpuBackend> = same_ref(ln);
            let shape = x.shape();
            let xs = cpu_values(x);
            let beta = ln.beta.as_ref().expect("a shift").val();
            let (y, _, _) =
                normalise_rows(&xs, &cpu_values(ln.gamma.val()), &cpu_values(beta), eps);
            cpu_tensor(y, shape)
        }
        Route::Burn(x) => ln.forward(x),
    }
}

/// What the LayerNorm backward needs: the normalised input, 1/std per row, gamma.
#[derive(Debug, Clone)]
pub(crate) struct NormState {
    xhat: Arc<Vec<f32>>,
    rstd: Arc<Vec<f32>>,
    gamma: Values,
}

#[derive(Debug)]
pub(crate) struct LayerNormBackward;

impl Backward<CpuBackend, 3> for LayerNormBackward {
    type State = NormState;

    fn backward(self, ops: Ops<NormState, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let s = ops.state;
        // dx is written over dy, each row after the column sums have read it.
        let mut dx = overwritable(grads.consume::<CpuBackend>(&ops.node));
        let dy = values_mut(&mut dx);
        // Slices bound once: a `Values` index in a loop would look the tensor up each time.
        let gamma: &[f32] = &s.gamma;
        let d = gamma.len();
        let rows = dy.len() / d;
        let (dgamma, dbeta) = column_sums(dy, &s.xhat, rows, d);
        dy.par_chunks_mut(ROWS * d)
            .zip(s.xhat.par_chunks(ROWS * d))
            .zip(s.rstd.par_chunks(ROWS))
            .for_each(|((dy, xh), r)| backward_block_wide(dy, xh, r, gamma));
        let [px, pg, pb] = ops.parents;
        if let Some(n) = px {
            grads.register::<CpuBackend>(n.id, dx);
        }
        if let Some(n) = pg {
            grads.register::<CpuBackend>(n.id, flex(dgamma, Shape::new([d])));
        }
        if let Some(n) = pb {
            grads.register::<CpuBackend>(n.id, flex(dbeta, Shape::new([d])));
        }
    }
}

pub(crate) fn fused_layer_norm<const D: usize>(
    x: Tensor<Ad, D>,
    gamma: Tensor<Ad, 1>,
    beta: Tensor<Ad, 1>,
    eps: f64,
) -> Tensor<Ad, D> {
    let (x, gamma, beta) = (primitive(x), primitive(gamma), primitive(beta));
    let shape = x.primitive.layout().shape().clone();
    let xs = contiguous_f32(&x.primitive);
    let g = contiguous_f32(&gamma.primitive);
    let b = contiguous_f32(&beta.primitive);
    let (y, xhat, rstd) = normalise_rows(&xs, &g, &b, eps);
    let out = flex(y, shape);
    record(LayerNormBackward, [&x, &gamma, &beta], out, || NormState {
        xhat: Arc::new(xhat),
        rstd: Arc::new(rstd),
        gamma: g,
    })
}

/// Each row of `x` (rows of `gamma.len()`) normalised, scaled and shifted: the output,
/// the normalised rows and 1/std per row.
fn normalise_rows(
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f64,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let d = gamma.len();
    let rows = x.len() / d;
    // SAFETY: each block of rows writes those rows' output, normalised rows and 1/std.
    let [y, xhat, rstd] = unsafe {
        written_whole([x.len(), x.len(), rows], |[y, xhat, rstd]| {
            y.par_chunks_mut(ROWS * d)
                .zip(xhat.par_chunks_mut(ROWS * d))
                .zip(rstd.par_chunks_mut(ROWS))
                .zip(x.par_chunks(ROWS * d))
                .for_each(|(((y, xh), r), x)| normalise_block_wide(y, xh, r, x, gamma, beta, eps))
        })
    };
    (y, xhat, rstd)
}

/// Rows per task: a row is too little work to hand to another thread.
const ROWS: usize = 32;

#[inline(always)]
fn normalise_block(
    y: &mut [f32],
    xhat: &mut [f32],
    rstd: &mut [f32],
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f64,
) {
    let d = gamma.len();
    let rows = y
        .chunks_exact_mut(d)
        .zip(xhat.chunks_exact_mut(d))
        .zip(rstd.iter_mut())
        .zip(x.chunks_exact(d));
    for (((y, xh), r), x) in rows {
        let mean = sum_map(x, |v| v) / d as f32;
        let var = sum_map(x, |v| (v - mean) * (v - mean)) / d as f32;
        *r = 1.0 / (var + eps as f32).sqrt();
        for i in 0..d {
            xh[i] = (x[i] - mean) * *r;
            y[i] = xh[i] * gamma[i] + beta[i];
        }
    }
}

/// Per row: dx = rstd * (g - mean(g) - xhat * mean(g * xhat)), g = dy * gamma, written
/// over dy.
#[inline(always)]
fn backward_block(dy: &mut [f32], xhat: &[f32], rstd: &[f32], gamma: &[f32]) {
    let d = gamma.len();
    let rows = dy.chunks_exact_mut(d).zip(xhat.chunks_exact(d)).zip(rstd);
    for ((dy, xh), &r) in rows {
        let (mut sg, mut sgx) = (0f32, 0f32);
        for i in 0..d {
            let g = dy[i] * gamma[i];
            sg += g;
            sgx += g * xh[i];
        }
        let (mg, mgx) = (sg / d as f32, sgx / d as f32);
        for i in 0..d {
            dy[i] = r * (dy[i] * gamma[i] - mg - xh[i] * mgx);
        }
    }
}
