//! Multi-head self-attention from timm's fused qkv projection, for every token or for the
//! first few (the class token: their outputs alone, every token's keys and values).

use super::approx::exp_nonpositive;
use super::cpu::{
    contiguous_f32, cpu_tensor, cpu_values, flex, primitive, record, same, written_whole, Values,
};
use super::dispatch::{route, Route};
use super::gemm::matmul;
use super::reduce::sum_map;
use super::wide::wide;
use crate::{CpuBackend, CpuTrainBackend as Ad};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::tensor::activation::softmax;
use burn::tensor::backend::Backend;
use burn::tensor::{Shape, Tensor};
use rayon::prelude::*;
use std::sync::Arc;

/// Multi-head self-attention from the fused qkv projection, in timm's layout: `qkv` is
/// `[B, N, 3C]` holding q, k, v each as `H` heads of `C / H` (`reshape(B, N, 3, H, Dh)`),
/// the result `[B, Q, C]` with the heads side by side, `softmax(q k^T * Dh^-0.5) v` for the
/// first `queries` (Q) tokens' queries against all N keys. On the CPU backends every
/// head's products run on strided views of `qkv` (no permuted copies) and the backward is
/// one pass per head; elsewhere burn's tensor operations compute it.
pub fn attention<B: Backend>(qkv: Tensor<B, 3>, heads: usize, queries: usize) -> Tensor<B, 3> {
    let [b, n, c3] = qkv.dims();
    assert!(
        (1..=n).contains(&queries),
        "{queries} queries of {n} tokens"
    );
    let dims = Dims {
        b,
        n,
        c: c3 / 3,
        heads,
        queries,
    };
    match route(qkv) {
        Route::Train(t) => same(fused_attention(t, dims)),
        Route::Infer(t) => {
            let data = cpu_values(t);
            let (out, _) = attention_forward(&data, dims, false);
            cpu_tensor(out, Shape::new([b, queries, dims.c]))
        }
        Route::Burn(t) => unfused(t, heads, queries),
    }
}

/// Multi-head attention from `[B, N, 3C]` to `[B, Q, C]` (the first `queries` tokens
/// attending) by burn's tensor operations: the path of every other backend (and of
/// [`crate::with_burn_modules`], the reference the fused kernel is tested against).
fn unfused<B: Backend>(qkv: Tensor<B, 3>, h: usize, queries: usize) -> Tensor<B, 3> {
    let [b, n, c3] = qkv.dims();
    let c = c3 / 3;
    let dh = c / h;
    // [B, N, 3C] -> [3, B, H, N, Dh]
    let qkv = qkv.reshape([b, n, 3, h, dh]).permute([2, 0, 3, 1, 4]);
    let q = qkv.clone().narrow(0, 0, 1).reshape([b, h, n, dh]);
    let q = q.narrow(2, 0, queries);
    let k = qkv.clone().narrow(0, 1, 1).reshape([b, h, n, dh]);
    let v = qkv.narrow(0, 2, 1).reshape([b, h, n, dh]);
    let scale = (dh as f64).powf(-0.5);
    let attn = softmax(q.matmul(k.swap_dims(2, 3)).mul_scalar(scale), 3);
    attn.matmul(v).swap_dims(1, 2).reshape([b, queries, c])
}

wide!(pub(crate) fn softmax_rows = softmax_rows_inline(s: &mut [f32], n: usize));
wide!(fn softmax_backward_wide = softmax_backward(ds: &mut [f32], p: &[f32], n: usize));

#[inline(always)]
fn softmax_rows_inline(s: &mut [f32], n: usize) {
    for row in s.chunks_exact_mut(n) {
        let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
        row.iter_mut().for_each(|v| *v = exp_nonpositive(*v - max));
        let inv = 1.0 / sum_map(row, |v| v);
        row.iter_mut().for_each(|v| *v *= inv);
    }
}

/// An attention's shapes: `b` images of `n` tokens `c` wide in `heads` heads, the first
/// `queries` tokens attending.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Dims {
    b: usize,
    n: usize,
    c: usize,
    heads: usize,
    queries: usize,
}

/// The attention output `[B, Q, C]` and, when `keep`, the probabilities `[B, H, Q, N]`.
pub(crate) fn attention_forward(qkv: &[f32], d: Dims, keep: bool) -> (Vec<f32>, Vec<f32>) {
    let Dims {
        b,
        n,
        c,
        heads,
        queries: nq,
    } = d;
    let dh = c / heads;
    let scale = (dh as f32).powf(-0.5);
    // One image's heads: the output's columns of every head, and the probabilities in
    // `p`, one head after another (`keep`) or each over the last (scratch).
    let image = |bi: usize, out: &mut [f32], p: &mut [f32]| {
        let x = &qkv[bi * n * 3 * c..(bi + 1) * n * 3 * c];
        for h in 0..heads {
            let s = if keep {
                &mut p[h * nq * n..][..nq * n]
            } else {
                &mut *p
            };
            let (q, k, v) = (&x[h * dh..], &x[c + h * dh..], &x[2 * c + h * dh..]);
            matmul(nq, dh, n, scale, q, (3 * c, 1), k, (1, 3 * c), s, n);
            softmax_rows(s, n);
            let o = &mut out[h * dh..];
            matmul(nq, n, dh, 1.0, s, (n, 1), v, (3 * c, 1), o, c);
        }
    };
    // SAFETY: each image's heads write all of its output's columns (dh each) and, kept,
    // every head's probabilities (a product, then the softmax over it).
    let [out, probs] = unsafe {
        written_whole(
            [b * nq * c, if keep { b * heads * nq * n } else { 0 }],
            |[out, probs]| {
                let out = out.par_chunks_mut(nq * c).enumerate();
                if keep {
                    out.zip(probs.par_chunks_mut(heads * nq * n))
                        .for_each(|((bi, out), p)| image(bi, out, p));
                } else {
                    out.for_each_init(|| vec![0f32; nq * n], |s, (bi, out)| image(bi, out, s));
                }
            },
        )
    };
    (out, probs)
}

/// `dS = P (dP - rowsum(dP P))` over rows of `n`, written over `ds` (holding dP).
#[inline(always)]
fn softmax_backward(ds: &mut [f32], p: &[f32], n: usize) {
    for (dsr, pr) in ds.chunks_exact_mut(n).zip(p.chunks_exact(n)) {
        let dot: f32 = dsr.iter().zip(pr).map(|(a, b)| a * b).sum();
        dsr.iter_mut()
            .zip(pr)
            .for_each(|(d, p)| *d = p * (*d - dot));
    }
}

#[derive(Debug, Clone)]
pub(crate) struct AttentionState {
    qkv: Values,
    probs: Arc<Vec<f32>>,
    dims: Dims,
}

#[derive(Debug)]
pub(crate) struct AttentionBackward;

impl Backward<CpuBackend, 1> for AttentionBackward {
    type State = AttentionState;

    fn backward(self, ops: Ops<AttentionState, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let s = ops.state;
        let Dims {
            b,
            n,
            c,
            heads,
            queries: nq,
        } = s.dims;
        let dh = c / heads;
        let scale = (dh as f32).powf(-0.5);
        let dout = contiguous_f32(&grads.consume::<CpuBackend>(&ops.node));
        // One image's dQ, dK and dV columns, head by head (`rows`: the strides of q, k,
        // v and their gradients, inside rows of 3C).
        let rows = (3 * c, 1);
        let image = |bi: usize, dx: &mut [f32]| {
            let x = &s.qkv[bi * n * 3 * c..(bi + 1) * n * 3 * c];
            let go = &dout[bi * nq * c..(bi + 1) * nq * c];
            let mut ds = vec![0f32; nq * n];
            for h in 0..heads {
                let p = &s.probs[(bi * heads + h) * nq * n..][..nq * n];
                let (q, k, v) = (&x[h * dh..], &x[c + h * dh..], &x[2 * c + h * dh..]);
                let g = &go[h * dh..];
                let (dq, dk, dv) = (h * dh, c + h * dh, 2 * c + h * dh);
                // dV = P^T dO
                matmul(n, nq, dh, 1.0, p, (1, n), g, (c, 1), &mut dx[dv..], 3 * c);
                // dP = dO V^T, then dS = P (dP - rowsum(dP P))
                matmul(nq, dh, n, 1.0, g, (c, 1), v, (1, 3 * c), &mut ds, n);
                softmax_backward_wide(&mut ds, p, n);
                // dQ = scale dS K (the attending tokens' rows), dK = scale dS^T Q
                matmul(nq, n, dh, scale, &ds, (n, 1), k, rows, &mut dx[dq..], 3 * c);
                matmul(n, nq, dh, scale, &ds, (1, n), q, rows, &mut dx[dk..], 3 * c);
            }
            // The queries of tokens that did not attend have no gradient.
            for row in dx.chunks_exact_mut(3 * c).skip(nq) {
                row[..c].fill(0.0);
            }
        };
        // SAFETY: each image's heads write all of its dK and dV columns and the attending
        // tokens' dQ (dh columns each), the other tokens' dQ zeroed after.
        let [dqkv] = unsafe {
            written_whole([b * n * 3 * c], |[dqkv]| {
                let images = dqkv.par_chunks_mut(n * 3 * c).enumerate();
                images.for_each(|(bi, dx)| image(bi, dx))
            })
        };
        let [parent] = ops.parents;
        if let Some(node) = parent {
            grads.register::<CpuBackend>(node.id, flex(dqkv, Shape::new([b, n, 3 * c])));
        }
    }
}

pub(crate) fn fused_attention(qkv: Tensor<Ad, 3>, dims: Dims) -> Tensor<Ad, 3> {
    let qkv = primitive(qkv);
    let data = contiguous_f32(&qkv.primitive);
    // The probabilities are kept for the backward (training is the tracked case).
    let (out, probs) = attention_forward(&data, dims, true);
    let out = flex(out, Shape::new([dims.b, dims.queries, dims.c]));
    record(AttentionBackward, [&qkv], out, || AttentionState {
        qkv: data,
        probs: Arc::new(probs),
        dims,
    })
}
