//! Fused CPU kernels for training: LayerNorm, BatchNorm (train mode, alone, with the ReLU
//! after it, or with a ResNet block's residual and ReLU), attention, Linear, GELU and
//! conv2d, forward and backward each in one pass over contiguous data, as autodiff
//! operations of their own, their products by the `gemm` crate. burn builds the norms from
//! about ten broadcasting element-wise operations whose backward walks strided views; on
//! the CPU training backend ([`CpuTrainBackend`]) these kernels replace them. Every other
//! backend (CUDA, f16) takes burn's modules unchanged: the choice is made at run time by
//! the backend's type, so the model code stays generic. Sums run in a fixed order, so a
//! step gives the same result whichever thread ran what.

use crate::{CpuBackend, CpuTrainBackend};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::NodeId;
use burn::backend::flex::FlexTensor;
use burn::nn::conv::Conv2d;
use burn::nn::{BatchNorm, LayerNorm, Linear, PaddingConfig2d};
use burn::tensor::backend::Backend;
use burn::tensor::ops::FloatTensor;
use burn::tensor::{DType, Shape, Tensor, TensorData, TensorPrimitive};
use rayon::prelude::*;
use std::any::Any;
use std::ops::Range;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

static ENABLED: AtomicBool = AtomicBool::new(true);

/// Turn the fused kernels off (burn's modules everywhere) or on again: for benchmarks
/// that time both in one run.
pub fn set_enabled(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// `x` as a `U` when it is one (same type), else `x` back.
fn downcast<T: 'static, U: 'static>(x: T) -> Result<U, T> {
    let boxed: Box<dyn Any> = Box::new(x);
    match boxed.downcast::<U>() {
        Ok(u) => Ok(*u),
        Err(boxed) => Err(*boxed.downcast::<T>().expect("the value's own type")),
    }
}

/// `x` as the type it is known to be (a backend checked a moment before).
fn same<T: 'static, U: 'static>(x: T) -> U {
    downcast(x).unwrap_or_else(|_| unreachable!("the backend was matched before"))
}

type Ad = CpuTrainBackend;

fn primitive<const D: usize>(t: Tensor<Ad, D>) -> FloatTensor<Ad> {
    t.into_primitive().tensor()
}

/// The output `out` of operation `op` on `parents`, recorded in the autodiff graph with
/// the state its backward needs (built only when a parent wants a gradient).
fn record<BO, const N: usize, const D: usize>(
    op: BO,
    parents: [&FloatTensor<Ad>; N],
    out: FlexTensor,
    state: impl FnOnce() -> BO::State,
) -> Tensor<Ad, D>
where
    BO: Backward<CpuBackend, N>,
{
    let nodes = parents.map(|p| p.node.clone());
    let t = match op
        .prepare::<NoCheckpointing>(nodes)
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(state(), out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Tensor::from_primitive(TensorPrimitive::Float(t))
}

/// A CPU tensor of `data` in `shape`, as backend `B` (which is the CPU backend).
fn cpu_tensor<B: Backend, const D: usize>(data: Vec<f32>, shape: Shape) -> Tensor<B, D> {
    same(Tensor::<CpuBackend, D>::from_primitive(
        TensorPrimitive::Float(flex(data, shape)),
    ))
}

/// A CPU tensor's f32 values in row-major order, read in place when the tensor is
/// contiguous (copied only from a strided view); cloning shares them.
#[derive(Debug, Clone)]
struct Values(FlexTensor);

impl std::ops::Deref for Values {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        self.0.as_slice().expect("contiguous f32")
    }
}

fn contiguous_f32(t: &FlexTensor) -> Values {
    Values(t.to_contiguous())
}

/// A CPU tensor as a contiguous buffer to overwrite in place (a backward's incoming
/// gradient, an optimiser's parameter): burn's own buffer when nothing else holds it (no
/// new one to allocate and zero), else a copy (`storage_mut` copies a shared buffer).
pub fn overwritable(t: FlexTensor) -> FlexTensor {
    match t.layout().contiguous_offsets() {
        Some(_) => t,
        None => t.to_contiguous(),
    }
}

/// The f32 values of a tensor made by [`overwritable`], to write.
pub fn values_mut(t: &mut FlexTensor) -> &mut [f32] {
    let (start, end) = t.layout().contiguous_offsets().expect("contiguous");
    &mut t.storage_mut::<f32>()[start..end]
}

/// The sum of `f(x)` over `xs` in 16 interleaved partial sums, so that the additions
/// vectorise (a single running sum waits on each addition); the order is fixed, so the
/// result is too.
#[inline]
fn sum_map(xs: &[f32], f: impl Fn(f32) -> f32) -> f32 {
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
#[inline]
fn sum_pairs(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> (f32, f32)) -> (f32, f32) {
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

fn flex(data: Vec<f32>, shape: Shape) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(data, shape))
}

/// `ln.forward(x)` (with `ln`'s epsilon, `eps`), fused on the CPU training backend.
pub fn layer_norm<B: Backend, const D: usize>(
    ln: &LayerNorm<B>,
    x: Tensor<B, D>,
    eps: f64,
) -> Tensor<B, D> {
    let fused = match (
        downcast::<_, Tensor<Ad, D>>(x),
        (ln as &dyn Any).downcast_ref(),
    ) {
        (Ok(x), Some(ln)) if x.dtype() == DType::F32 && enabled() => {
            let ln: &LayerNorm<Ad> = ln;
            match &ln.beta {
                Some(beta) => Ok(fused_layer_norm(x, ln.gamma.val(), beta.val(), eps)),
                None => Err(same::<_, Tensor<B, D>>(x)),
            }
        }
        (Ok(x), _) => Err(same::<_, Tensor<B, D>>(x)),
        (Err(x), _) => Err(x),
    };
    match fused {
        Ok(y) => same(y),
        Err(x) => ln.forward(x),
    }
}

/// What the LayerNorm backward needs: the normalised input, 1/std per row, gamma.
#[derive(Debug, Clone)]
struct NormState {
    xhat: Arc<Vec<f32>>,
    rstd: Arc<Vec<f32>>,
    gamma: Values,
}

/// What the BatchNorm backward needs: the input itself (its buffer, shared) with the
/// batch mean and 1/std per channel, from which it recomputes the normalised input (so
/// the forward writes no normalised copy), gamma, and what recomputes the mask of a ReLU
/// that follows.
#[derive(Debug, Clone)]
struct BatchNormState {
    x: Values,
    mean: Vec<f32>,
    rstd: Vec<f32>,
    gamma: Values,
    relu: Option<ReluMask>,
    shape: Shape,
}

/// A following ReLU passes the gradient where `xhat gamma + beta (+ residual) > 0`.
#[derive(Debug, Clone)]
struct ReluMask {
    beta: Values,
    residual: Option<Values>,
}

#[derive(Debug)]
struct LayerNormBackward;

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
        // Per row: dx = rstd * (g - mean(g) - xhat * mean(g * xhat)), g = dy * gamma.
        dy.par_chunks_mut(d)
            .zip(s.xhat.par_chunks(d))
            .zip(s.rstd.par_iter())
            .for_each(|((dy, xh), &r)| {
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
            });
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

/// Over the rows of `dy` and `xhat` ([rows, d]): (sum of dy * xhat, sum of dy) per column.
/// Fixed blocks of rows, one per thread, summed in block order (the same sums whichever
/// thread ran which block).
fn column_sums(dy: &[f32], xhat: &[f32], rows: usize, d: usize) -> (Vec<f32>, Vec<f32>) {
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
fn add_in_order(blocks: Vec<(Vec<f32>, Vec<f32>)>, lens: [usize; 2]) -> (Vec<f32>, Vec<f32>) {
    let (mut a, mut b) = (vec![0f32; lens[0]], vec![0f32; lens[1]]);
    for (pa, pb) in blocks {
        a.iter_mut().zip(&pa).for_each(|(s, v)| *s += v);
        b.iter_mut().zip(&pb).for_each(|(s, v)| *s += v);
    }
    (a, b)
}

fn fused_layer_norm<const D: usize>(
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
    let (gs, bs): (&[f32], &[f32]) = (&g, &b);
    let d = g.len();
    let rows = xs.len() / d;
    let mut y = vec![0f32; xs.len()];
    let mut xhat = vec![0f32; xs.len()];
    let mut rstd = vec![0f32; rows];
    y.par_chunks_mut(d)
        .zip(xhat.par_chunks_mut(d))
        .zip(rstd.par_iter_mut())
        .zip(xs.par_chunks(d))
        .for_each(|(((y, xh), r), x)| {
            let mean = sum_map(x, |v| v) / d as f32;
            let var = sum_map(x, |v| (v - mean) * (v - mean)) / d as f32;
            *r = 1.0 / (var + eps as f32).sqrt();
            for i in 0..d {
                xh[i] = (x[i] - mean) * *r;
                y[i] = xh[i] * gs[i] + bs[i];
            }
        });
    let out = flex(y, shape);
    record(LayerNormBackward, [&x, &gamma, &beta], out, || NormState {
        xhat: Arc::new(xhat),
        rstd: Arc::new(rstd),
        gamma: g,
    })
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
enum After<T> {
    Nothing,
    Relu,
    AddRelu(T),
}

fn batch_norm_then<B: Backend>(
    bn: &BatchNorm<B>,
    x: Tensor<B, 4>,
    after: After<Tensor<B, 4>>,
) -> Tensor<B, 4> {
    let cpu = (bn as &dyn Any).downcast_ref::<BatchNorm<Ad>>();
    if let (Some(bn), true) = (cpu, x.dtype() == DType::F32 && enabled()) {
        let after = match after {
            After::Nothing => After::Nothing,
            After::Relu => After::Relu,
            After::AddRelu(r) => After::AddRelu(same::<_, Tensor<Ad, 4>>(r)),
        };
        return same(fused_batch_norm(bn, same(x), after));
    }
    let y = bn.forward(x);
    match after {
        After::Nothing => y,
        After::Relu => burn::tensor::activation::relu(y),
        After::AddRelu(r) => burn::tensor::activation::relu(y + r),
    }
}

/// The BatchNorm backward: `dx`, `dgamma`, `dbeta`, and, when a ReLU follows, the
/// gradient at its input (which is the residual's, when one was added).
fn batch_norm_backward(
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
            let mut g = vec![0f32; dy.len()];
            let dy = &*dy;
            g.par_chunks_mut(hw).enumerate().for_each(|(plane, g)| {
                let ch = plane % c;
                let o = plane * hw..(plane + 1) * hw;
                let (dy, x, r) = (&dy[o.clone()], &x[o.clone()], &r[o]);
                let (mean, rs, ga, be) = (s.mean[ch], s.rstd[ch], gamma[ch], beta[ch]);
                for (((g, &d), &x), &r) in g.iter_mut().zip(dy).zip(x).zip(r) {
                    *g = if (x - mean) * rs * ga + be + r > 0.0 {
                        d
                    } else {
                        0.0
                    };
                }
            });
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
            let (mean, rs, (a, b)) = (s.mean[ch], s.rstd[ch], mask(ch));
            let (mut sd, mut sdx) = (0f32, 0f32);
            for bi in 0..n {
                let o = (bi * c + ch) * hw..(bi * c + ch + 1) * hw;
                let (d, dx) = sum_pairs(&g[o.clone()], &x[o], |d, x| {
                    let xh = (x - mean) * rs;
                    let d = if xh * a + b > 0.0 { d } else { 0.0 };
                    (d, d * xh)
                });
                sd += d;
                sdx += dx;
            }
            (sd, sdx)
        })
        .collect();
    let masked_ref = masked.as_deref();
    dy.par_chunks_mut(hw).enumerate().for_each(|(plane, dx)| {
        let ch = plane % c;
        let (sd, sdx) = sums[ch];
        let (mean, rs, (a, b)) = (s.mean[ch], s.rstd[ch], mask(ch));
        let scale = gamma[ch] * rs;
        let o = plane * hw..(plane + 1) * hw;
        let x = &x[o.clone()];
        let step = |d: f32, x: f32| {
            let xh = (x - mean) * rs;
            let d = if xh * a + b > 0.0 { d } else { 0.0 };
            scale * (d - sd / m - xh * sdx / m)
        };
        match masked_ref {
            Some(g) => dx
                .iter_mut()
                .zip(&g[o])
                .zip(x)
                .for_each(|((dx, &d), &x)| *dx = step(d, x)),
            None => dx.iter_mut().zip(x).for_each(|(dx, &x)| *dx = step(*dx, x)),
        }
    });
    let dgamma = sums.iter().map(|s| s.1).collect();
    let dbeta = sums.iter().map(|s| s.0).collect();
    (dx, dgamma, dbeta, masked)
}

/// Registers the BatchNorm gradients of the parents that want them: x, gamma, beta.
fn register_batch_norm_grads(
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
struct BatchNormBackward;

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
struct BatchNormAddReluBackward;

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

fn fused_batch_norm(
    bn: &BatchNorm<Ad>,
    x: Tensor<Ad, 4>,
    after: After<Tensor<Ad, 4>>,
) -> Tensor<Ad, 4> {
    let device = x.device();
    let [n, c, h, w] = x.dims();
    let hw = h * w;
    let m = (n * hw) as f32;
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
        .map(|ch| {
            let plane = |bi: usize| &xv[(bi * c + ch) * hw..(bi * c + ch + 1) * hw];
            let mean = (0..n).map(|bi| sum_map(plane(bi), |v| v)).sum::<f32>() / m;
            let var = (0..n)
                .map(|bi| sum_map(plane(bi), |v| (v - mean) * (v - mean)))
                .sum::<f32>()
                / m;
            (mean, var)
        })
        .collect();
    let eps = bn.epsilon as f32;
    let rstd: Vec<f32> = stats.iter().map(|&(_, v)| 1.0 / (v + eps).sqrt()).collect();
    let mut y = vec![0f32; xs.len()];
    y.par_chunks_mut(hw).enumerate().for_each(|(plane, y)| {
        let ch = plane % c;
        let (mean, r) = (stats[ch].0, rstd[ch]);
        let x = &xv[plane * hw..(plane + 1) * hw];
        let (g, b) = (gv[ch], bv[ch]);
        for (y, &x) in y.iter_mut().zip(x) {
            *y = (x - mean) * r * g + b;
        }
        if let Some(res) = rv {
            let res = &res[plane * hw..(plane + 1) * hw];
            y.iter_mut().zip(res).for_each(|(y, r)| *y += r);
        }
        if relu {
            y.iter_mut().for_each(|v| *v = v.max(0.0));
        }
    });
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

/// Multi-head self-attention from the fused qkv projection, in timm's layout: `qkv` is
/// `[B, N, 3C]` holding q, k, v each as `H` heads of `C / H` (`reshape(B, N, 3, H, Dh)`),
/// the result `[B, N, C]` with the heads side by side, `softmax(q k^T * Dh^-0.5) v`. On the
/// CPU backends every head's products run on strided views of `qkv` (no permuted copies)
/// and the backward is one pass per head; elsewhere `unfused` computes it.
pub fn attention<B: Backend>(
    qkv: Tensor<B, 3>,
    heads: usize,
    unfused: impl FnOnce(Tensor<B, 3>) -> Tensor<B, 3>,
) -> Tensor<B, 3> {
    if qkv.dtype() != DType::F32 || !enabled() {
        return unfused(qkv);
    }
    let qkv = match downcast::<_, Tensor<Ad, 3>>(qkv) {
        Ok(t) => return same(fused_attention(t, heads)),
        Err(t) => t,
    };
    match downcast::<_, Tensor<CpuBackend, 3>>(qkv) {
        Ok(t) => {
            let [b, n, c3] = t.dims();
            let data = contiguous_f32(&t.into_primitive().tensor());
            let (out, _) = attention_forward(&data, [b, n, c3 / 3], heads, false);
            cpu_tensor(out, Shape::new([b, n, c3 / 3]))
        }
        Err(t) => unfused(t),
    }
}

/// `C = alpha * A B` for row-major views given by pointer offsets and row strides
/// (column stride 1), or transposed (`*_t`: the view's rows are the matrix's columns);
/// one thread (the callers split their work over the threads, each output element summed
/// by one call, so the result does not depend on the threads' timing).
#[allow(clippy::too_many_arguments)]
fn gemm(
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
enum Product {
    Overwrite,
    /// `C += alpha A B`: sums over images without a buffer per image.
    Add,
}

/// `C (=|+=) alpha A B` by the `gemm` crate on `threads` threads (it splits the output in
/// blocks, each summed over all of `k` by one thread): row-major views given by row and
/// column strides.
#[allow(clippy::too_many_arguments)]
fn product(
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

fn softmax_rows(s: &mut [f32], n: usize) {
    for row in s.chunks_exact_mut(n) {
        let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
        row.iter_mut().for_each(|v| *v = exp_nonpositive(*v - max));
        let inv = 1.0 / sum_map(row, |v| v);
        row.iter_mut().for_each(|v| *v *= inv);
    }
}

/// e^x for x <= 0 (softmax's shifted logits), within 3e-7 relative for x >= -87 and a
/// tiny positive number below, where e^x underflows: x = n ln 2 + r with |r| <= ln 2 / 2,
/// e^r by its Taylor polynomial to r^7, 2^n from the exponent bits. Only multiplications,
/// additions and conversions, so it vectorises, unlike libm's scalar `expf`.
fn exp_nonpositive(x: f32) -> f32 {
    // 1.5 * 2^23: adding it rounds to the nearest integer in f32 (SSE2, no round op).
    const ROUND: f32 = 12_582_912.0;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.clamp(-87.0, 0.0);
    let n = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.0 / 5040.0;
    for c in [
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ] {
        p = p * r + c;
    }
    f32::from_bits(((n as i32 + 127) << 23) as u32) * p
}

/// The attention output `[B, N, C]` and, when `keep`, the probabilities `[B, H, N, N]`.
fn attention_forward(
    qkv: &[f32],
    [b, n, c]: [usize; 3],
    heads: usize,
    keep: bool,
) -> (Vec<f32>, Vec<f32>) {
    let dh = c / heads;
    let scale = (dh as f32).powf(-0.5);
    let mut out = vec![0f32; b * n * c];
    // The probabilities of every head (the backward needs them; without `keep` they are
    // only scratch).
    let mut probs = vec![0f32; b * heads * n * n];
    out.par_chunks_mut(n * c)
        .zip(probs.par_chunks_mut(heads * n * n))
        .enumerate()
        .for_each(|(bi, (out, p))| {
            let x = &qkv[bi * n * 3 * c..(bi + 1) * n * 3 * c];
            for h in 0..heads {
                let s = &mut p[h * n * n..(h + 1) * n * n];
                let (q, k, v) = (&x[h * dh..], &x[c + h * dh..], &x[2 * c + h * dh..]);
                gemm(n, dh, n, scale, q, (3 * c, 1), k, (1, 3 * c), s, n);
                softmax_rows(s, n);
                gemm(
                    n,
                    n,
                    dh,
                    1.0,
                    s,
                    (n, 1),
                    v,
                    (3 * c, 1),
                    &mut out[h * dh..],
                    c,
                );
            }
        });
    if !keep {
        probs = Vec::new();
    }
    (out, probs)
}

#[derive(Debug, Clone)]
struct AttentionState {
    qkv: Values,
    probs: Arc<Vec<f32>>,
    dims: [usize; 4],
}

#[derive(Debug)]
struct AttentionBackward;

impl Backward<CpuBackend, 1> for AttentionBackward {
    type State = AttentionState;

    fn backward(self, ops: Ops<AttentionState, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let s = ops.state;
        let [b, n, c, heads] = s.dims;
        let dh = c / heads;
        let scale = (dh as f32).powf(-0.5);
        let dout = contiguous_f32(&grads.consume::<CpuBackend>(&ops.node));
        let mut dqkv = vec![0f32; b * n * 3 * c];
        dqkv.par_chunks_mut(n * 3 * c)
            .enumerate()
            .for_each(|(bi, dx)| {
                let x = &s.qkv[bi * n * 3 * c..(bi + 1) * n * 3 * c];
                let go = &dout[bi * n * c..(bi + 1) * n * c];
                let mut ds = vec![0f32; n * n];
                for h in 0..heads {
                    let p = &s.probs[(bi * heads + h) * n * n..(bi * heads + h + 1) * n * n];
                    let (q, k, v) = (&x[h * dh..], &x[c + h * dh..], &x[2 * c + h * dh..]);
                    let g = &go[h * dh..];
                    // dV = P^T dO
                    gemm(
                        n,
                        n,
                        dh,
                        1.0,
                        p,
                        (1, n),
                        g,
                        (c, 1),
                        &mut dx[2 * c + h * dh..],
                        3 * c,
                    );
                    // dP = dO V^T, then dS = P (dP - rowsum(dP P))
                    gemm(n, dh, n, 1.0, g, (c, 1), v, (1, 3 * c), &mut ds, n);
                    for (dsr, pr) in ds.chunks_exact_mut(n).zip(p.chunks_exact(n)) {
                        let dot: f32 = dsr.iter().zip(pr).map(|(a, b)| a * b).sum();
                        dsr.iter_mut()
                            .zip(pr)
                            .for_each(|(d, p)| *d = p * (*d - dot));
                    }
                    // dQ = scale dS K, dK = scale dS^T Q
                    gemm(
                        n,
                        n,
                        dh,
                        scale,
                        &ds,
                        (n, 1),
                        k,
                        (3 * c, 1),
                        &mut dx[h * dh..],
                        3 * c,
                    );
                    gemm(
                        n,
                        n,
                        dh,
                        scale,
                        &ds,
                        (1, n),
                        q,
                        (3 * c, 1),
                        &mut dx[c + h * dh..],
                        3 * c,
                    );
                }
            });
        let [parent] = ops.parents;
        if let Some(node) = parent {
            grads.register::<CpuBackend>(node.id, flex(dqkv, Shape::new([b, n, 3 * c])));
        }
    }
}

fn fused_attention(qkv: Tensor<Ad, 3>, heads: usize) -> Tensor<Ad, 3> {
    let [b, n, c3] = qkv.dims();
    let c = c3 / 3;
    let qkv = primitive(qkv);
    let data = contiguous_f32(&qkv.primitive);
    // The probabilities are kept for the backward (training is the tracked case).
    let (out, probs) = attention_forward(&data, [b, n, c], heads, true);
    let out = flex(out, Shape::new([b, n, c]));
    record(AttentionBackward, [&qkv], out, || AttentionState {
        qkv: data,
        probs: Arc::new(probs),
        dims: [b, n, c, heads],
    })
}

/// [`gemm`] into a contiguous `m x n` output on all the worker threads: its rows split
/// across them where there are enough (on these shapes faster than gemm's own threading),
/// else gemm's own threading. Either way each output element is summed by one thread.
#[allow(clippy::too_many_arguments)]
fn par_gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &[f32],
    strides_b: (usize, usize),
    c: &mut [f32],
) {
    let threads = rayon::current_num_threads();
    if threads == 1 || m < 2 || m * k * n < 1 << 18 {
        return gemm(m, k, n, 1.0, a, (rsa, csa), b, strides_b, c, n);
    }
    // A few row blocks per thread, so that uneven blocks even out.
    let rows = m.div_ceil(2 * threads);
    if rows < 16 {
        let views = [(a, (rsa, csa)), (b, strides_b)];
        return product(m, k, n, 1.0, views, c, n, Product::Overwrite, threads);
    }
    c.par_chunks_mut(rows * n).enumerate().for_each(|(i, c)| {
        let a = &a[i * rows * rsa..];
        gemm(c.len() / n, k, n, 1.0, a, (rsa, csa), b, strides_b, c, n);
    });
}

/// `l.forward(x)`: `x W + b` over the last axis; fused on the CPU backends (the three
/// products of forward and backward as row-blocked sgemm over the worker threads, the
/// bias added in the same pass), burn's module elsewhere.
pub fn linear<B: Backend, const D: usize>(l: &Linear<B>, x: Tensor<B, D>) -> Tensor<B, D> {
    if x.dtype() != DType::F32 || !enabled() || l.bias.is_none() {
        return l.forward(x);
    }
    let x = match (
        downcast::<_, Tensor<Ad, D>>(x),
        (l as &dyn Any).downcast_ref(),
    ) {
        (Ok(x), Some(l)) => return same(fused_linear(l, x)),
        (Ok(x), None) => same::<_, Tensor<B, D>>(x),
        (Err(x), _) => x,
    };
    match (
        downcast::<_, Tensor<CpuBackend, D>>(x),
        (l as &dyn Any).downcast_ref(),
    ) {
        (Ok(x), Some(l)) => {
            let l: &Linear<CpuBackend> = l;
            let mut dims = x.dims();
            let xs = contiguous_f32(&x.into_primitive().tensor());
            let w = contiguous_f32(&l.weight.val().into_primitive().tensor());
            let bias = contiguous_f32(
                &l.bias
                    .as_ref()
                    .expect("a bias")
                    .val()
                    .into_primitive()
                    .tensor(),
            );
            dims[D - 1] = bias.len();
            let y = linear_forward(&xs, &w, &bias);
            cpu_tensor(y, Shape::new(dims))
        }
        (Ok(x), None) => l.forward(same::<_, Tensor<B, D>>(x)),
        (Err(x), _) => l.forward(x),
    }
}

/// `x [M, in] W [in, out] + bias`.
fn linear_forward(x: &[f32], w: &[f32], bias: &[f32]) -> Vec<f32> {
    let out = bias.len();
    let d_in = w.len() / out;
    let m = x.len() / d_in;
    let mut y = vec![0f32; m * out];
    par_gemm(m, d_in, out, x, (d_in, 1), w, (out, 1), &mut y);
    y.par_chunks_mut(out)
        .for_each(|row| row.iter_mut().zip(bias).for_each(|(v, b)| *v += b));
    y
}

#[derive(Debug, Clone)]
struct LinearState {
    x: Values,
    w: Values,
    x_shape: Shape,
    d_out: usize,
}

#[derive(Debug)]
struct LinearBackward;

impl Backward<CpuBackend, 3> for LinearBackward {
    type State = LinearState;

    fn backward(self, ops: Ops<LinearState, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let s = ops.state;
        let out = s.d_out;
        let d_in = s.w.len() / out;
        let m = s.x.len() / d_in;
        let dy = contiguous_f32(&grads.consume::<CpuBackend>(&ops.node));
        let [px, pw, pb] = ops.parents;
        if let Some(node) = px {
            // dx = dy W^T
            let mut dx = vec![0f32; m * d_in];
            par_gemm(m, out, d_in, &dy, (out, 1), &s.w, (1, out), &mut dx);
            grads.register::<CpuBackend>(node.id, flex(dx, s.x_shape.clone()));
        }
        if let Some(node) = pw {
            // dW = x^T dy
            let mut dw = vec![0f32; d_in * out];
            par_gemm(d_in, m, out, &s.x, (1, d_in), &dy, (out, 1), &mut dw);
            grads.register::<CpuBackend>(node.id, flex(dw, Shape::new([d_in, out])));
        }
        if let Some(node) = pb {
            let ones = vec![1f32; m];
            let mut db = vec![0f32; out];
            gemm(1, m, out, 1.0, &ones, (m, 1), &dy, (out, 1), &mut db, out);
            grads.register::<CpuBackend>(node.id, flex(db, Shape::new([out])));
        }
    }
}

fn fused_linear<const D: usize>(l: &Linear<Ad>, x: Tensor<Ad, D>) -> Tensor<Ad, D> {
    let mut dims = x.dims();
    let (x, w) = (primitive(x), primitive(l.weight.val()));
    let b = primitive(l.bias.as_ref().expect("a bias").val());
    let x_shape = x.primitive.layout().shape().clone();
    let xs = contiguous_f32(&x.primitive);
    let ws = contiguous_f32(&w.primitive);
    let bs = contiguous_f32(&b.primitive);
    let y = linear_forward(&xs, &ws, &bs);
    dims[D - 1] = bs.len();
    let out = flex(y, Shape::new(dims));
    let d_out = bs.len();
    record(LinearBackward, [&x, &w, &b], out, || LinearState {
        x: xs,
        w: ws,
        x_shape,
        d_out,
    })
}

/// erf by a rational approximation in x^2 on [-4, 4] (erf is +-1 to f32 precision
/// outside): only multiplications, additions and one division, so it vectorises; within
/// 1e-6 of the exact function (tested).
#[inline]
fn erf_fast(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = -2.726_142_3e-10_f32;
    for a in [
        2.770_681_4e-8,
        -2.101_024e-6,
        -5.692_506_4e-5,
        -7.349_906_3e-4,
        -2.9546e-3,
        -1.609_603_3e-2,
    ] {
        p = p * x2 + a;
    }
    let mut q = -1.456_607_2e-5_f32;
    for b in [-2.133_740_6e-4, -1.682_827e-3, -7.373_329e-3, -1.426_474e-2] {
        q = q * x2 + b;
    }
    x * p / q
}

/// Exact GELU, `x Phi(x)` (timm's and PyTorch's default), fused on the CPU backends.
pub fn gelu<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    if x.dtype() != DType::F32 || !enabled() {
        return burn::tensor::activation::gelu(x);
    }
    let x = match downcast::<_, Tensor<Ad, D>>(x) {
        Ok(x) => return same(fused_gelu(x)),
        Err(x) => x,
    };
    match downcast::<_, Tensor<CpuBackend, D>>(x) {
        Ok(x) => {
            let shape = x.shape();
            let mut v = contiguous_f32(&x.into_primitive().tensor()).to_vec();
            v.par_chunks_mut(4096)
                .for_each(|c| c.iter_mut().for_each(|x| *x = gelu_value(*x)));
            cpu_tensor(v, shape)
        }
        Err(x) => burn::tensor::activation::gelu(x),
    }
}

#[inline]
fn gelu_value(x: f32) -> f32 {
    0.5 * x * (1.0 + erf_fast(x * std::f32::consts::FRAC_1_SQRT_2))
}

#[derive(Debug)]
struct GeluBackward;

impl Backward<CpuBackend, 1> for GeluBackward {
    type State = (Values, Shape);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (x, shape) = ops.state;
        let mut dx = overwritable(grads.consume::<CpuBackend>(&ops.node));
        let dy = values_mut(&mut dx);
        // d/dx x Phi(x) = Phi(x) + x phi(x)
        let k = 0.5 * std::f32::consts::FRAC_2_SQRT_PI * std::f32::consts::FRAC_1_SQRT_2;
        dy.par_chunks_mut(4096)
            .zip(x.par_chunks(4096))
            .for_each(|(d, x)| {
                for (d, &x) in d.iter_mut().zip(x) {
                    let cdf = 0.5 * (1.0 + erf_fast(x * std::f32::consts::FRAC_1_SQRT_2));
                    *d *= cdf + x * k * exp_nonpositive(-0.5 * x * x);
                }
            });
        let [parent] = ops.parents;
        if let Some(node) = parent {
            debug_assert_eq!(dx.layout().shape(), &shape);
            grads.register::<CpuBackend>(node.id, dx);
        }
    }
}

fn fused_gelu<const D: usize>(x: Tensor<Ad, D>) -> Tensor<Ad, D> {
    let x = primitive(x);
    let shape = x.primitive.layout().shape().clone();
    let xs = contiguous_f32(&x.primitive);
    let mut y = vec![0f32; xs.len()];
    y.par_chunks_mut(4096)
        .zip(xs.par_chunks(4096))
        .for_each(|(y, x)| y.iter_mut().zip(x).for_each(|(y, &x)| *y = gelu_value(x)));
    let out = flex(y, shape.clone());
    record(GeluBackward, [&x], out, || (xs, shape))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fast_erf_is_within_1e6_of_the_exact_one() {
        let mut worst = 0f64;
        for i in -60_000..=60_000 {
            let x = i as f64 * 1e-4;
            let exact = libm_erf(x);
            worst = worst.max((erf_fast(x as f32) as f64 - exact).abs());
        }
        assert!(worst < 1e-6, "max error {worst:e}");
        assert_eq!(erf_fast(0.0), 0.0);
        assert!((erf_fast(10.0) - 1.0).abs() < 1e-6);
    }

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

    #[test]
    fn the_fast_exp_is_within_3e7_of_the_exact_one() {
        let mut worst = 0f64;
        for i in 0..=870_000 {
            let x = -(i as f32) * 1e-4;
            let exact = (x as f64).exp();
            worst = worst.max((exp_nonpositive(x) as f64 - exact).abs() / exact);
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        let tiny = exp_nonpositive(-1e4);
        assert!(tiny > 0.0 && tiny < 1e-37, "{tiny}");
    }

    /// erf by its Taylor series (|x| < 3) and its asymptotic continued fraction beyond,
    /// in f64: an independent reference.
    fn libm_erf(x: f64) -> f64 {
        if x.abs() < 3.0 {
            let (mut term, mut sum) = (x, x);
            for n in 1..200 {
                term *= -x * x / n as f64;
                sum += term / (2 * n + 1) as f64;
            }
            2.0 / std::f64::consts::PI.sqrt() * sum
        } else {
            // erfc(x) = exp(-x^2) / sqrt(pi) * 1 / (x + 1/2 / (x + 1 / (x + 3/2 / (x + ...))))
            let a = x.abs();
            let mut f = a;
            for k in (1..60).rev() {
                f = a + (k as f64 / 2.0) / f;
            }
            let erfc = (-a * a).exp() / std::f64::consts::PI.sqrt() / f;
            (1.0 - erfc).copysign(x)
        }
    }
}

/// A convolution runs the whole batch as one product below this many output pixels per
/// image and from this many weights on (see [`ConvGeometry::batched`]).
const BATCHED_BELOW_PIXELS: usize = 100;
const BATCHED_FROM_WEIGHTS: usize = 1 << 19;

/// The geometry of a 2-D convolution (groups 1, dilation 1, symmetric padding).
#[derive(Debug, Clone, Copy)]
struct ConvGeometry {
    cin: usize,
    h: usize,
    w: usize,
    kh: usize,
    kw: usize,
    stride: [usize; 2],
    pad: [usize; 2],
    ho: usize,
    wo: usize,
}

impl ConvGeometry {
    /// Rows of the unfolded input (`Cin * kh * kw`).
    fn k(&self) -> usize {
        self.cin * self.kh * self.kw
    }
    fn p(&self) -> usize {
        self.ho * self.wo
    }
    /// A 1x1 convolution of stride 1 without padding reads the input as it is.
    fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == [1, 1] && self.pad == [0, 0]
    }

    /// The output columns `ox` whose input column `ox * sw + j - pw` lies inside the
    /// image (the others read the padding).
    fn inside(&self, j: usize) -> std::ops::Range<usize> {
        let (sw, pw) = (self.stride[1], self.pad[1]);
        let lo = pw.saturating_sub(j).div_ceil(sw).min(self.wo);
        let hi = if self.w + pw > j {
            ((self.w + pw - j - 1) / sw + 1).min(self.wo)
        } else {
            0
        };
        lo..hi.max(lo)
    }

    /// Whether all the batch's images go through one product, their columns side by
    /// side: per image, a product this thin with this many weights spends its time
    /// packing the weights and rewriting the weight gradient rather than multiplying
    /// (ResNet-50's last stage, 7 x 7 pixels: 10 to 25 % faster batched; wider images
    /// and smaller weights are faster per image).
    fn batched(&self, cout: usize) -> bool {
        self.p() < BATCHED_BELOW_PIXELS && cout * self.k() >= BATCHED_FROM_WEIGHTS
    }

    /// The rows of `channels` of `cols[K, P]` for one image `x[Cin, H, W]` (zeros where
    /// the kernel reaches the padding): `cols` starts at the first of these rows, and
    /// rows lie `ld` apart.
    fn unfold(&self, x: &[f32], cols: &mut [f32], ld: usize, channels: Range<usize>) {
        let (p, [sh, sw], [ph, pw]) = (self.p(), self.stride, self.pad);
        for (c_row, c) in channels.enumerate() {
            for i in 0..self.kh {
                for j in 0..self.kw {
                    let row = &mut cols[((c_row * self.kh + i) * self.kw + j) * ld..][..p];
                    let cols_in = self.inside(j);
                    for oy in 0..self.ho {
                        let y = (oy * sh + i) as isize - ph as isize;
                        let out = &mut row[oy * self.wo..(oy + 1) * self.wo];
                        if y < 0 || y >= self.h as isize || cols_in.is_empty() {
                            out.fill(0.0);
                            continue;
                        }
                        let src = &x[(c * self.h + y as usize) * self.w..][..self.w];
                        out[..cols_in.start].fill(0.0);
                        out[cols_in.end..].fill(0.0);
                        let first = cols_in.start * sw + j - pw;
                        let out = &mut out[cols_in.clone()];
                        if sw == 1 {
                            out.copy_from_slice(&src[first..first + out.len()]);
                        } else {
                            let src = src[first..].iter().step_by(sw);
                            out.iter_mut().zip(src).for_each(|(o, &v)| *o = v);
                        }
                    }
                }
            }
        }
    }

    /// The unfolded columns of the `n` images of `x`, side by side: `cols[K, n P]`.
    fn unfold_batch(&self, x: &[f32], n: usize, cols: &mut [f32]) {
        let (p, image, taps) = (self.p(), self.cin * self.h * self.w, self.kh * self.kw);
        let ld = n * p;
        // Blocks of whole channels, a few per thread (each image's columns of a row are
        // written by the task that owns the row).
        let per_task = self.cin.div_ceil(4 * rayon::current_num_threads()).max(1);
        cols.par_chunks_mut(per_task * taps * ld)
            .enumerate()
            .for_each(|(t, rows)| {
                let channels = t * per_task..((t + 1) * per_task).min(self.cin);
                for (b, x) in x.chunks_exact(image).take(n).enumerate() {
                    self.unfold(x, &mut rows[b * p..], ld, channels.clone());
                }
            });
    }

    /// The adjoint of [`ConvGeometry::unfold`] over all channels: `dx[Cin, H, W] +=
    /// fold(dcols)`, the rows of `dcols` `ld` apart.
    fn fold(&self, dcols: &[f32], ld: usize, dx: &mut [f32]) {
        let (p, [sh, sw], [ph, pw]) = (self.p(), self.stride, self.pad);
        for c in 0..self.cin {
            for i in 0..self.kh {
                for j in 0..self.kw {
                    let row = &dcols[((c * self.kh + i) * self.kw + j) * ld..][..p];
                    let cols_in = self.inside(j);
                    for oy in 0..self.ho {
                        let y = (oy * sh + i) as isize - ph as isize;
                        if y < 0 || y >= self.h as isize || cols_in.is_empty() {
                            continue;
                        }
                        let dst = &mut dx[(c * self.h + y as usize) * self.w..][..self.w];
                        let g = &row[oy * self.wo..(oy + 1) * self.wo][cols_in.clone()];
                        let first = cols_in.start * sw + j - pw;
                        if sw == 1 {
                            let dst = &mut dst[first..first + g.len()];
                            dst.iter_mut().zip(g).for_each(|(d, &g)| *d += g);
                        } else {
                            let dst = dst[first..].iter_mut().step_by(sw);
                            dst.zip(g).for_each(|(d, &g)| *d += g);
                        }
                    }
                }
            }
        }
    }
}

/// The geometry of `conv` on an input of `dims`, when the fused kernel covers it.
fn conv_geometry<B: Backend>(conv: &Conv2d<B>, [_, cin, h, w]: [usize; 4]) -> Option<ConvGeometry> {
    let [kh, kw] = conv.kernel_size;
    let pad = match conv.padding {
        PaddingConfig2d::Valid => [0, 0],
        PaddingConfig2d::Explicit(t, l, b, r) if t == b && l == r => [t, l],
        _ => return None,
    };
    if conv.groups != 1 || conv.dilation != [1, 1] || h + 2 * pad[0] < kh || w + 2 * pad[1] < kw {
        return None;
    }
    let [sh, sw] = conv.stride;
    Some(ConvGeometry {
        cin,
        h,
        w,
        kh,
        kw,
        stride: [sh, sw],
        pad,
        ho: (h + 2 * pad[0] - kh) / sh + 1,
        wo: (w + 2 * pad[1] - kw) / sw + 1,
    })
}

/// `conv.forward(x)` for `[N, C, H, W]`: on the CPU backends an unfold (im2col) and one
/// sgemm per image, images over the worker threads (or, for few pixels and many weights,
/// the whole batch's columns side by side in one product), and for training a backward
/// of the same shape (the weight gradient summed over images, the input gradient folded
/// back); burn's module elsewhere, and for grouped or dilated convolutions.
pub fn conv2d<B: Backend>(conv: &Conv2d<B>, x: Tensor<B, 4>) -> Tensor<B, 4> {
    let geometry = conv_geometry(conv, x.dims());
    let Some(g) = geometry.filter(|_| x.dtype() == DType::F32 && enabled()) else {
        return conv.forward(x);
    };
    let x = match (
        downcast::<_, Tensor<Ad, 4>>(x),
        (conv as &dyn Any).downcast_ref(),
    ) {
        (Ok(x), Some(conv)) => return same(fused_conv2d(conv, x, g)),
        (Ok(x), None) => same::<_, Tensor<B, 4>>(x),
        (Err(x), _) => x,
    };
    match (
        downcast::<_, Tensor<CpuBackend, 4>>(x),
        (conv as &dyn Any).downcast_ref(),
    ) {
        (Ok(x), Some(conv)) => {
            let conv: &Conv2d<CpuBackend> = conv;
            let n = x.dims()[0];
            let xs = contiguous_f32(&x.into_primitive().tensor());
            let ws = contiguous_f32(&conv.weight.val().into_primitive().tensor());
            let bias = conv
                .bias
                .as_ref()
                .map(|b| contiguous_f32(&b.val().into_primitive().tensor()));
            let cout = ws.len() / g.k();
            let y = conv_forward(&xs, &ws, bias.as_deref(), n, cout, g);
            cpu_tensor(y, Shape::new([n, cout, g.ho, g.wo]))
        }
        (Ok(x), None) => conv.forward(same::<_, Tensor<B, 4>>(x)),
        (Err(x), _) => conv.forward(x),
    }
}

fn conv_forward(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    n: usize,
    cout: usize,
    g: ConvGeometry,
) -> Vec<f32> {
    let (k, p, image) = (g.k(), g.p(), g.cin * g.h * g.w);
    let mut y = vec![0f32; n * cout * p];
    if g.batched(cout) {
        let ld = n * p;
        with_scratch([k * ld, cout * ld], |[cols, ys]| {
            g.unfold_batch(x, n, cols);
            par_gemm(cout, k, ld, w, (k, 1), cols, (ld, 1), ys);
            y.par_chunks_mut(cout * p).enumerate().for_each(|(b, y)| {
                for (co, row) in y.chunks_exact_mut(p).enumerate() {
                    row.copy_from_slice(&ys[co * ld + b * p..][..p]);
                    if let Some(bias) = bias {
                        row.iter_mut().for_each(|v| *v += bias[co]);
                    }
                }
            });
        });
        return y;
    }
    y.par_chunks_mut(cout * p).enumerate().for_each(|(b, y)| {
        let xb = &x[b * image..(b + 1) * image];
        if g.is_pointwise() {
            gemm(cout, k, p, 1.0, w, (k, 1), xb, (p, 1), y, p);
        } else {
            with_scratch([k * p, 0], |[cols, _]| {
                g.unfold(xb, cols, p, 0..g.cin);
                gemm(cout, k, p, 1.0, w, (k, 1), cols, (p, 1), y, p);
            });
        }
        if let Some(bias) = bias {
            for (row, &bv) in y.chunks_exact_mut(p).zip(bias) {
                row.iter_mut().for_each(|v| *v += bv);
            }
        }
    });
    y
}

thread_local! {
    /// Each worker thread's buffers for unfolded columns, kept between calls: a fresh
    /// zeroed buffer per image was a tenth of the convolutions' time (zeroing and page
    /// faults), and every user overwrites all it reads.
    static SCRATCH: std::cell::RefCell<[Vec<f32>; 2]> = const { std::cell::RefCell::new([Vec::new(), Vec::new()]) };
}

/// `f` with two scratch buffers of `lens` (their contents are left from earlier use).
fn with_scratch<R>(lens: [usize; 2], f: impl FnOnce([&mut [f32]; 2]) -> R) -> R {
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

#[derive(Debug, Clone)]
struct ConvState {
    x: Values,
    w: Values,
    n: usize,
    cout: usize,
    geometry: ConvGeometry,
}

#[derive(Debug)]
struct ConvBackward;

impl ConvBackward {
    fn run(s: &ConvState, dy: &[f32], want_x: bool) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let g = s.geometry;
        if g.batched(s.cout) {
            return Self::run_batched(s, dy, want_x);
        }
        let (k, p, cout, image) = (g.k(), g.p(), s.cout, g.cin * g.h * g.w);
        // Per image: dW += dy_b cols_b^T, dcols = W^T dy_b folded into dx_b (only when the
        // input wants a gradient). The images go in fixed groups, one per thread, each
        // with its own weight gradient, summed in group order: the sums do not depend on
        // which thread ran which group.
        let per_group = s.n.div_ceil(rayon::current_num_threads().max(1)).max(1);
        let mut dx = vec![0f32; s.n * image];
        let partials: Vec<(Vec<f32>, Vec<f32>)> = dx
            .par_chunks_mut(per_group * image)
            .enumerate()
            .map(|(group, dxg)| {
                let (mut dw, mut db) = (vec![0f32; cout * k], vec![0f32; cout]);
                let unfolded = if g.is_pointwise() { 0 } else { k * p };
                with_scratch([unfolded, unfolded], |[cols, dcols]| {
                    for (i, dxb) in dxg.chunks_mut(image).enumerate() {
                        let b = group * per_group + i;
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
                            if g.is_pointwise() {
                                gemm(k, cout, p, 1.0, &s.w, (1, k), dyb, (p, 1), dxb, p);
                            } else {
                                gemm(k, cout, p, 1.0, &s.w, (1, k), dyb, (p, 1), dcols, p);
                                g.fold(dcols, p, dxb);
                            }
                        }
                    }
                });
                (dw, db)
            })
            .collect();
        let (dw, db) = add_in_order(partials, [cout * k, cout]);
        (dx, dw, db)
    }

    /// [`ConvBackward::run`] with all the images in one product each: `dy` and the
    /// unfolded input with the images side by side, `dW = dy cols^T`, `dcols = W^T dy`
    /// (in the columns' buffer, which `dW` no longer needs) folded back per image.
    fn run_batched(s: &ConvState, dy: &[f32], want_x: bool) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let g = s.geometry;
        let (k, p, cout, image, n) = (g.k(), g.p(), s.cout, g.cin * g.h * g.w, s.n);
        let ld = n * p;
        let mut dx = vec![0f32; if want_x { n * image } else { 0 }];
        let mut dw = vec![0f32; cout * k];
        let db = with_scratch([cout * ld, k * ld], |[dys, cols]| {
            let db: Vec<f32> = dys
                .par_chunks_mut(ld)
                .enumerate()
                .map(|(co, row)| {
                    for (b, seg) in row.chunks_exact_mut(p).enumerate() {
                        seg.copy_from_slice(&dy[(b * cout + co) * p..][..p]);
                    }
                    sum_map(row, |v| v)
                })
                .collect();
            g.unfold_batch(&s.x, n, cols);
            par_gemm(cout, ld, k, dys, (ld, 1), cols, (1, ld), &mut dw);
            if want_x {
                par_gemm(k, cout, ld, &s.w, (1, k), dys, (ld, 1), cols);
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

impl Backward<CpuBackend, 3> for ConvBackward {
    type State = ConvState;

    fn backward(self, ops: Ops<ConvState, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let s = ops.state;
        let g = s.geometry;
        let dy = contiguous_f32(&grads.consume::<CpuBackend>(&ops.node));
        let [px, pw, pb] = ops.parents;
        let (dx, dw, db) = Self::run(&s, &dy, px.is_some());
        if let Some(node) = px {
            grads.register::<CpuBackend>(node.id, flex(dx, Shape::new([s.n, g.cin, g.h, g.w])));
        }
        if let Some(node) = pw {
            let shape = Shape::new([s.cout, g.cin, g.kh, g.kw]);
            grads.register::<CpuBackend>(node.id, flex(dw, shape));
        }
        if let Some(node) = pb {
            grads.register::<CpuBackend>(node.id, flex(db, Shape::new([s.cout])));
        }
    }
}

fn fused_conv2d(conv: &Conv2d<Ad>, x: Tensor<Ad, 4>, g: ConvGeometry) -> Tensor<Ad, 4> {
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
        Some(b) => record(ConvBackward, [&x, &w, b], out, state),
        None => record(ConvNoBiasBackward, [&x, &w], out, state),
    }
}

/// [`ConvBackward`] for a convolution without bias (two parents).
#[derive(Debug)]
struct ConvNoBiasBackward;

impl Backward<CpuBackend, 2> for ConvNoBiasBackward {
    type State = ConvState;

    fn backward(self, ops: Ops<ConvState, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let s = ops.state;
        let g = s.geometry;
        let dy = contiguous_f32(&grads.consume::<CpuBackend>(&ops.node));
        let [px, pw] = ops.parents;
        let (dx, dw, _) = ConvBackward::run(&s, &dy, px.is_some());
        if let Some(node) = px {
            grads.register::<CpuBackend>(node.id, flex(dx, Shape::new([s.n, g.cin, g.h, g.w])));
        }
        if let Some(node) = pw {
            let shape = Shape::new([s.cout, g.cin, g.kh, g.kw]);
            grads.register::<CpuBackend>(node.id, flex(dw, shape));
        }
    }
}
