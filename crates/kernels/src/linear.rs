//! Linear (`x W + b` over the last axis), forward and backward as row-blocked products.

use super::cpu::{
    contiguous_f32, cpu_tensor, cpu_values, flex, primitive, record, same, same_ref, written_whole,
    Values,
};
use super::dispatch::{route, Route};
use super::gemm::{column_sums, par_matmul, par_matmul_then};
use crate::{CpuBackend, CpuTrainBackend as Ad};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::nn::Linear;
use burn::tensor::backend::Backend;
use burn::tensor::{Shape, Tensor};

/// `l.forward(x)`: `x W + b` over the last axis; fused on the CPU backends (the three
/// products of forward and backward as row-blocked sgemm over the worker threads, the
/// bias added in the same pass), burn's module elsewhere.
pub fn linear<B: Backend, const D: usize>(l: &Linear<B>, x: Tensor<B, D>) -> Tensor<B, D> {
    if l.bias.is_none() {
        return l.forward(x);
    }
    match route(x) {
        Route::Train(x) => same(fused_linear(same_ref(l), x)),
        Route::Infer(x) => {
            let l: &Linear<CpuBackend> = same_ref(l);
            let mut dims = x.dims();
            let xs = cpu_values(x);
            let w = cpu_values(l.weight.val());
            let bias = l.bias.as_ref().expect("a bias").val();
            let bias = cpu_values(bias);
            dims[D - 1] = bias.len();
            cpu_tensor(linear_forward(&xs, &w, &bias), Shape::new(dims))
        }
        Route::Burn(x) => l.forward(x),
    }
}

/// `x [M, in] W [in, out] + bias`.
pub(crate) fn linear_forward(x: &[f32], w: &[f32], bias: &[f32]) -> Vec<f32> {
    let out = bias.len();
    let d_in = w.len() / out;
    let m = x.len() / d_in;
    let add_bias = |rows: &mut [f32]| {
        for row in rows.chunks_exact_mut(out) {
            row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
        }
    };
    // SAFETY: the product writes all m x out values, then the bias is added to them.
    let [y] = unsafe {
        written_whole([m * out], |[y]| {
            par_matmul_then(m, d_in, out, x, (d_in, 1), w, (out, 1), y, add_bias)
        })
    };
    y
}

#[derive(Debug, Clone)]
pub(crate) struct LinearState {
    x: Values,
    w: Values,
    x_shape: Shape,
    d_out: usize,
}

#[derive(Debug)]
pub(crate) struct LinearBackward;

impl Backward<CpuBackend, 3> for LinearBackward {
    type State = LinearState;

    fn backward(self, ops: Ops<LinearState, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let s = ops.state;
        let out = s.d_out;
        let d_in = s.w.len() / out;
        let m = s.x.len() / d_in;
        let dy = contiguous_f32(&grads.consume::<CpuBackend>(&ops.node));
        let [px, pw, pb] = ops.parents;
        // dx and (dW, db) in one fork: the threads take row blocks of both products, with
        // no wait for the first before the second begins.
        let (dx, (dw, db)) = rayon::join(
            || {
                px.is_some().then(|| {
                    // dx = dy W^T; SAFETY: the product writes all m x d_in values.
                    let [dx] = unsafe {
                        written_whole([m * d_in], |[dx]| {
                            par_matmul(m, out, d_in, &dy, (out, 1), &s.w, (1, out), dx)
                        })
                    };
                    dx
                })
            },
            || {
                let dw = pw.is_some().then(|| {
                    // dW = x^T dy; SAFETY: the product writes all d_in x out values.
                    let [dw] = unsafe {
                        written_whole([d_in * out], |[dw]| {
                            par_matmul(d_in, m, out, &s.x, (1, d_in), &dy, (out, 1), dw)
                        })
                    };
                    dw
                });
                (dw, pb.is_some().then(|| column_sums(&dy, m, out)))
            },
        );
        if let (Some(node), Some(dx)) = (px, dx) {
            grads.register::<CpuBackend>(node.id, flex(dx, s.x_shape.clone()));
        }
        if let (Some(node), Some(dw)) = (pw, dw) {
            grads.register::<CpuBackend>(node.id, flex(dw, Shape::new([d_in, out])));
        }
        if let (Some(node), Some(db)) = (pb, db) {
            grads.register::<CpuBackend>(node.id, flex(db, Shape::new([out])));
        }
    }
}

pub(crate) fn fused_linear<const D: usize>(l: &Linear<Ad>, x: Tensor<Ad, D>) -> Tensor<Ad, D> {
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
