//! BatchNorm of `[N, C, H, W]` in train mode, alone, with the ReLU after it, or with a
//! ResNet block's residual and ReLU, forward and backward in one pass each.

use super::cpu::{
    contiguous_f32, cpu_tensor, cpu_values, flex, overwritable, primitive, record, same, same_ref,
    values_mut, written_whole, Values,
};
use super::dispatch::{route, Route};
use super::reduce::{sum_map, sum_pairs};
use super::wide::wide;
use crate::{CpuBackend, CpuTrainBackend as Ad};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::autodiff::NodeId;
use burn::backend::flex::FlexTensor;
use burn::nn::BatchNorm;
use burn::tensor::backend::Backend;
use burn::tensor::{Shape, Tensor, TensorData};
use rayon::prelude::*;

/// What the BatchNorm backward needs: the input itself (its buffer, shared) with the
/// batch mean and 1/std per channel, from which it recomputes the normalised input (so
/// the forward writes no normalised copy), gamma, and what recomputes the mask of a ReLU
/// that follows.
#[derive(Debug, Clone)]
pub(crate) struct BatchNormState {
    x: Values,
    mean: Vec<f32>,
    rstd: Vec<f32>,
    gamma: Values,
    relu: Option<ReluMask>,
    shape: Shape,
}

/// A following ReLU passes the gradient where `xhat gamma + beta (+ residual) > 0`.
#[derive(Debug, Clone)]
pub(crate) struct ReluMask {
    beta: Values,
    residual: Option<Values>,
}

/// `bn.forward(x)` for `[N, C, H, W]`, fused on the CPU training backend: batch
/// statistics (biased variance, as burn's), running statistics updated as burn does
/// (`running * (1 - momentum) + batch * momentum`).
pub fn batch_norm<B: Backend>(bn: &BatchNorm<B>, x: Tensor<B, 4>) -> Tensor<B, 4> {
    batch_norm_then(bn, x, After::Nothing)
}

/// `relu(bn.forward(x))`, in one pass when fused (the ReLU's mask is recomputed from the
/// normalised input in the backward, so nothing more is kept).
pub fn batch_norm_relu<B: Backend>(bn: &BatchNorm<B>, x: Tensor<B, 4>) -> Tensor<B, 4> {
    batch_norm_then(bn, x, After::Relu)
}

/// `relu(bn.forward(x) + residual)` (the end of a ResNet block), in one pass when fused.
pub fn batch_norm_add_relu<B: Backend>(
    bn: &BatchNorm<B>,
    x: Tensor<B, 4>,
    residual: Tensor<B, 4>,
) -> Tensor<B, 4> {
    batch_norm_then(bn, x, After::AddRelu(residual))
}

/// What follows the BatchNorm in the same pass.
pub(crate) enum After<T> {
    Nothing,
    Relu,
    AddRelu(T),
}

impl<T> After<T> {
    fn map<U>(self, f: impl FnOnce(T) -> U) -> After<U> {
        match self {
            After::Nothing => After::Nothing,
            After::Relu => After::Relu,
            After::AddRelu(r) => After::AddRelu(f(r)),
        }
    }
}

fn batch_norm_then<B: Backend>(
    bn: &BatchNorm<B>,
    x: Tensor<B, 4>,
    after: After<Tensor<B, 4>>,
) -> Tensor<B, 4> {
    match route(x) {
        Route::Train(x) => same(fused_batch_norm(same_ref(bn), x, after.map(same))),
        Route::Infer(x) => same(batch_norm_inference(same_ref(bn), x, after.map(same))),
        Route::Burn(x) => {
            let y = bn.forward(x);
            match after {
                After::Nothing => y,
                After::Relu => burn::tensor::activation::relu(y),
                After::AddRelu(r) => burn::tensor::activation::relu(y + r),
            }
        }
    }
}

/// Inference: the running statistics in place of the batch's (as burn's module without
/// autodiff), then what follows, in one pass.
fn batch_norm_inference(
    bn: &BatchNorm<CpuBackend>,
    x: Tensor<CpuBackend, 4>,
    after: After<Tensor<CpuBackend, 4>>,
) -> Tensor<CpuBackend, 4> {
    let [n, c, h, w] = x.dims();
    let hw = h * w;
    let (mean, var) = (
        cpu_values(bn.running_mean.value()),
        cpu_values(bn.running_var.value()),
    );
    let (gamma, beta) = (cpu_values(bn.gamma.val()), cpu_values(bn.beta.val()));
    let relu = !matches!(after, After::Nothing);
    let residual = match after {
        After::AddRelu(r) => {
            assert_eq!(r.dims(), [n, c, h, w], "the residual's shape");
            Some(cpu_values(r))
        }
        _ => None,
    };
    let xs = cpu_values(x);
    let eps = bn.epsilon as f32;
    // SAFETY: every plane of y is written from its plane of x.
    let [y] = unsafe {
        written_whole([xs.len()], |[y]| {
            y.par_chunks_mut(hw).enumerate().for_each(|(plane, y)| {
                let ch = plane % c;
                let rstd = 1.0 / (var[ch] + eps).sqrt();
                let o = plane * hw..(plane + 1) * hw;
                let res = residual.as_deref().map(|r| &r[o.clone()]);
                let affine = [mean[ch], rstd, gamma[ch], beta[ch]];
                normalise_plane(y, &xs[o], res, affine, relu);
            });
        })
    };
    cpu_tensor(y, Shape::new([n, c, h, w]))
}

/// The BatchNorm backward: `dx`, `dgamma`, `dbeta`, and, when a ReLU follows, the
/// gradient at its input (which is the residual's, when one was added).
pub(crate) fn batch_norm_backward(
    s: &BatchNormState,
    dy: FlexTensor,
) -> (FlexTensor, Vec<f32>, Vec<f32>, Option<Vec<f32>>) {
    let dims = s.shape.dims::<4>();
    let (n, c, hw) = (dims[0], dims[1], dims[2] * dims[3]);
    let m = (n * hw) as f32;
    let (x, gamma): (&[f32], &[f32]) = (&s.x, &s.gamma);
    // dx is written over dy, each element after the sums have read it.
    let mut dx = overwritable(dy);
    let dy = values_mut(&mut dx);
    // A ReLU after a residual: its masked gradient is the residual's gradient too, so it
    // is made once. A ReLU alone: its mask is applied as the gradient is read (below).
    let masked = match &s.relu {
        Some(ReluMask {
            beta,
            residual: Some(r),
        }) => {
            let dy = &*dy;
            // SAFETY: every plane of g is written from its plane of dy.
            let [g] = unsafe {
                written_whole([dy.len()], |[g]| {
                    g.par_chunks_mut(hw).enumerate().for_each(|(plane, g)| {
                        let ch = plane % c;
                        let o = plane * hw..(plane + 1) * hw;
                        let (dy, x, r) = (&dy[o.clone()], &x[o.clone()], &r[o]);
                        let affine = [s.mean[ch], s.rstd[ch], gamma[ch], beta[ch]];
                        mask_after_residual(g, dy, x, r, affine);
                    })
                })
            };
            Some(g)
        }
        _ => None,
    };
    // The gradient passes where `xhat * a + b > 0`: the ReLU's own mask, or (a, b) = (0,
    // 1), which passes everything, where it was applied already or there is none.
    let mask = |ch: usize| match &s.relu {
        Some(ReluMask {
            beta,
            residual: None,
        }) => (gamma[ch], beta[ch]),
        _ => (0.0, 1.0),
    };
    // Per channel, over N x H x W: the LayerNorm formula with the roles of rows and
    // columns exchanged.
    let g: &[f32] = masked.as_deref().unwrap_or(dy);
    let sums: Vec<(f32, f32)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            let (a, b) = mask(ch);
            // Not through wide!: for AVX2 the compiler branches on each lane's mask.
            gradient_sums(g, x, [n, c, hw, ch], [s.mean[ch], s.rstd[ch], a, b])
        })
        .collect();
    let masked_ref = masked.as_deref();
    dy.par_chunks_mut(hw).enumerate().for_each(|(plane, dx)| {
        let ch = plane % c;
        let (sd, sdx) = sums[ch];
        let (a, b) = mask(ch);
        let o = plane * hw..(plane + 1) * hw;
        let g = masked_ref.map(|g| &g[o.clone()]);
        let plane = PlaneGradient {
            mean: s.mean[ch],
            rstd: s.rstd[ch],
            mask: (a, b),
            scale: gamma[ch] * s.rstd[ch],
            sums: (sd, sdx),
            count: m,
        };
        input_gradient(dx, g, &x[o], plane);
    });
    let dgamma = sums.iter().map(|s| s.1).collect();
    let dbeta = sums.iter().map(|s| s.0).collect();
    (dx, dgamma, dbeta, masked)
}

/// Registers the BatchNorm gradients of the parents that want them: x, gamma, beta.
pub(crate) fn register_batch_norm_grads(
    grads: &mut Gradients,
    [px, pg, pb]: [Option<NodeId>; 3],
    (dx, dg, db): (FlexTensor, Vec<f32>, Vec<f32>),
) {
    let c = dg.len();
    if let Some(id) = px {
        grads.register::<CpuBackend>(id, dx);
    }
    if let Some(id) = pg {
        grads.register::<CpuBackend>(id, flex(dg, Shape::new([c])));
    }
    if let Some(id) = pb {
        grads.register::<CpuBackend>(id, flex(db, Shape::new([c])));
    }
}

#[derive(Debug)]
pub(crate) struct BatchNormBackward;

impl Backward<CpuBackend, 3> for BatchNormBackward {
    type State = BatchNormState;

    fn backward(self, ops: Ops<BatchNormState, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let s = ops.state;
        let (dx, dg, db, _) = batch_norm_backward(&s, grads.consume::<CpuBackend>(&ops.node));
        let parents = ops.parents.map(|p| p.map(|n| n.id));
        register_batch_norm_grads(grads, parents, (dx, dg, db));
    }
}

/// [`BatchNormBackward`] with the residual added before the ReLU (a fourth parent).
#[derive(Debug)]
pub(crate) struct BatchNormAddReluBackward;

impl Backward<CpuBackend, 4> for BatchNormAddReluBackward {
    type State = BatchNormState;

    fn backward(self, ops: Ops<BatchNormState, 4>, grads: &mut Gradients, _: &mut Checkpointer) {
        let s = ops.state;
        let (dx, dg, db, dr) = batch_norm_backward(&s, grads.consume::<CpuBackend>(&ops.node));
        let [px, pg, pb, pr] = ops.parents.map(|p| p.map(|n| n.id));
        register_batch_norm_grads(grads, [px, pg, pb], (dx, dg, db));
        if let Some(id) = pr {
            let dr = dr.expect("the ReLU's gradient");
            grads.register::<CpuBackend>(id, flex(dr, s.shape.clone()));
        }
    }
}

pub(crate) fn fused_batch_norm(
    bn: &BatchNorm<Ad>,
    x: Tensor<Ad, 4>,
    after: After<Tensor<Ad, 4>>,
) -> Tensor<Ad, 4> {
    let device = x.device();
    let [n, c, h, w] = x.dims();
    let hw = h * w;
    let (x, gamma, beta) = (
        primitive(x),
        primitive(bn.gamma.val()),
        primitive(bn.beta.val()),
    );
    let shape = x.primitive.layout().shape().clone();
    let xs = contiguous_f32(&x.primitive);
    let g = contiguous_f32(&gamma.primitive);
    let b = contiguous_f32(&beta.primitive);
    let relu = !matches!(after, After::Nothing);
    let residual = match after {
        After::AddRelu(r) => {
            assert_eq!(r.dims(), [n, c, h, w], "the residual's shape");
            Some(primitive(r))
        }
        _ => None,
    };
    let rs = residual.as_ref().map(|r| contiguous_f32(&r.primitive));
    let (xv, gv, bv): (&[f32], &[f32], &[f32]) = (&xs, &g, &b);
    let rv = rs.as_deref();
    let stats: Vec<(f32, f32)> = (0..c)
        .into_par_iter()
        .map(|ch| channel_statistics(xv, [n, c, hw, ch]))
        .collect();
    let eps = bn.epsilon as f32;
    let rstd: Vec<f32> = stats.iter().map(|&(_, v)| 1.0 / (v + eps).sqrt()).collect();
    // SAFETY: every plane of y is written from its plane of x.
    let [y] = unsafe {
        written_whole([xs.len()], |[y]| {
            y.par_chunks_mut(hw).enumerate().for_each(|(plane, y)| {
                let ch = plane % c;
                let o = plane * hw..(plane + 1) * hw;
                let res = rv.map(|r| &r[o.clone()]);
                let affine = [stats[ch].0, rstd[ch], gv[ch], bv[ch]];
                normalise_plane(y, &xv[o], res, affine, relu);
            });
        })
    };
    // Running statistics, as burn updates them (outside the graph).
    let mo = bn.momentum;
    let update = |running: &burn::module::RunningState<Tensor<Ad, 1>>, batch: Vec<f32>| {
        let old = running
            .value_sync()
            .into_data()
            .convert::<f32>()
            .to_vec::<f32>()
            .expect("f32");
        let new: Vec<f32> = old
            .iter()
            .zip(&batch)
            .map(|(r, s)| r * (1.0 - mo) as f32 + s * mo as f32)
            .collect();
        running.update(Tensor::from_data(TensorData::new(new, [c]), &device));
    };
    update(&bn.running_mean, stats.iter().map(|s| s.0).collect());
    update(&bn.running_var, stats.iter().map(|s| s.1).collect());

    let out = flex(y, shape.clone());
    let state = || BatchNormState {
        x: xs,
        mean: stats.iter().map(|s| s.0).collect(),
        rstd,
        gamma: g,
        relu: relu.then(|| ReluMask {
            beta: b,
            residual: rs,
        }),
        shape,
    };
    match &residual {
        Some(r) => record(BatchNormAddReluBackward, [&x, &gamma, &beta, r], out, state),
        None => record(BatchNormBackward, [&x, &gamma, &beta], out, state),
    }
}

wide!(fn normalise_plane = normalise_plane_body(y: &mut [f32], x: &[f32], residual: Option<&[f32]>, affine: [f32; 4], relu: bool));
wide!(fn channel_statistics = channel_statistics_body(x: &[f32], dims: [usize; 4]) -> (f32, f32));
wide!(fn mask_after_residual = mask_after_residual_body(g: &mut [f32], dy: &[f32], x: &[f32], r: &[f32], affine: [f32; 4]));
wide!(fn input_gradient = input_gradient_body(dx: &mut [f32], g: Option<&[f32]>, x: &[f32], plane: PlaneGradient));

/// One plane: `y = (x - mean) rstd gamma + beta`, plus the residual, then the ReLU.
#[inline(always)]
fn normalise_plane_body(
    y: &mut [f32],
    x: &[f32],
    residual: Option<&[f32]>,
    [mean, rstd, gamma, beta]: [f32; 4],
    relu: bool,
) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y = (x - mean) * rstd * gamma + beta;
    }
    if let Some(res) = residual {
        y.iter_mut().zip(res).for_each(|(y, r)| *y += r);
    }
    if relu {
        y.iter_mut().for_each(|v| *v = v.max(0.0));
    }
}

/// Channel `ch` of `[n, c, hw]` values: the batch mean, then the biased variance about it.
#[inline(always)]
fn channel_statistics_body(x: &[f32], [n, c, hw, ch]: [usize; 4]) -> (f32, f32) {
    let m = (n * hw) as f32;
    let plane = |bi: usize| &x[(bi * c + ch) * hw..(bi * c + ch + 1) * hw];
    let mean = (0..n).map(|bi| sum_map(plane(bi), |v| v)).sum::<f32>() / m;
    let var = (0..n)
        .map(|bi| sum_map(plane(bi), |v| (v - mean) * (v - mean)))
        .sum::<f32>()
        / m;
    (mean, var)
}

/// The gradient through a ReLU after a residual: `dy` where `xhat gamma + beta + r > 0`.
#[inline(always)]
fn mask_after_residual_body(
    g: &mut [f32],
    dy: &[f32],
    x: &[f32],
    r: &[f32],
    [mean, rs, gamma, beta]: [f32; 4],
) {
    for (((g, &d), &x), &r) in g.iter_mut().zip(dy).zip(x).zip(r) {
        *g = passed(d, (x - mean) * rs * gamma + beta + r > 0.0);
    }
}

/// Channel `ch` of `[n, c, hw]`: the sums of the gradient `g` and of `g xhat`, `g` passed
/// where `xhat a + b > 0`.
#[inline(always)]
fn gradient_sums(
    g: &[f32],
    x: &[f32],
    [n, c, hw, ch]: [usize; 4],
    [mean, rs, a, b]: [f32; 4],
) -> (f32, f32) {
    let (mut sd, mut sdx) = (0f32, 0f32);
    for bi in 0..n {
        let o = (bi * c + ch) * hw..(bi * c + ch + 1) * hw;
        let (d, dx) = sum_pairs(&g[o.clone()], &x[o], |d, x| {
            let xh = (x - mean) * rs;
            let d = passed(d, xh * a + b > 0.0);
            (d, d * xh)
        });
        sd += d;
        sdx += dx;
    }
    (sd, sdx)
}

/// What one plane's input gradient needs of its channel.
#[derive(Clone, Copy)]
struct PlaneGradient {
    mean: f32,
    rstd: f32,
    /// `(a, b)`: the gradient passes where `xhat a + b > 0`.
    mask: (f32, f32),
    /// `gamma rstd`.
    scale: f32,
    /// The channel's sums of the (masked) gradient `d` and of `d xhat`.
    sums: (f32, f32),
    /// Values per channel, `N H W`.
    count: f32,
}

/// One plane's input gradient, written over `dx` (which holds the incoming gradient
/// unless `g` is given): `scale (d - sum d / m - xhat sum (d xhat) / m)`, `d` passed where
/// `xhat a + b > 0`.
#[inline(always)]
fn input_gradient_body(dx: &mut [f32], g: Option<&[f32]>, x: &[f32], plane: PlaneGradient) {
    let PlaneGradient {
        mean,
        rstd: rs,
        mask: (a, b),
        scale,
        sums: (sd, sdx),
        count: m,
    } = plane;
    let step = |d: f32, x: f32| {
        let xh = (x - mean) * rs;
        let d = passed(d, xh * a + b > 0.0);
        scale * (d - sd / m - xh * sdx / m)
    };
    match g {
        Some(g) => dx
            .iter_mut()
            .zip(g)
            .zip(x)
            .for_each(|((dx, &d), &x)| *dx = step(d, x)),
        None => dx.iter_mut().zip(x).for_each(|(dx, &x)| *dx = step(*dx, x)),
    }
}

/// `d` where `keep`, else `+0.0` (a ReLU's gradient mask; an infinite or NaN `d` is
/// masked too, as PyTorch's threshold backward does).
#[inline(always)]
fn passed(d: f32, keep: bool) -> f32 {
    f32::from_bits(d.to_bits() & (keep as u32).wrapping_neg())
}
