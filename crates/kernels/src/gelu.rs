//! Exact GELU, `x Phi(x)`, element-wise forward and backward.

use super::approx::{erf_fast, exp_nonpositive};
use super::cpu::{
    contiguous_f32, cpu_tensor, cpu_values, flex, overwritable, primitive, record, same,
    values_mut, written_whole, Values,
};
use super::dispatch::{route, Route};
use super::wide::wide;

wide!(fn gelu_forward_wide = gelu_forward(y: &mut [f32], x: &[f32]));
wide!(fn gelu_in_place_wide = gelu_in_place(x: &mut [f32]));
wide!(fn gelu_backward_wide = gelu_backward(d: &mut [f32], x: &[f32], k: f32));
use crate::{CpuBackend, CpuTrainBackend as Ad};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::tensor::backend::Backend;
use burn::tensor::{Shape, Tensor};
use rayon::prelude::*;

/// Exact GELU, `x Phi(x)` (timm's and PyTorch's default), fused on the CPU backends.
pub fn gelu<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    match route(x) {
        Route::Train(x) => same(fused_gelu(x)),
        Route::Infer(x) => {
            let shape = x.shape();
            let mut v = cpu_values(x).to_vec();
            v.par_chunks_mut(4096).for_each(gelu_in_place_wide);
            cpu_tensor(v, shape)
        }
        Route::Burn(x) => burn::tensor::activation::gelu(x),
    }
}

#[inline(always)]
pub(crate) fn gelu_value(x: f32) -> f32 {
    0.5 * x * (1.0 + erf_fast(x * std::f32::consts::FRAC_1_SQRT_2))
}

#[inline(always)]
fn gelu_forward(y: &mut [f32], x: &[f32]) {
    y.iter_mut().zip(x).for_each(|(y, &x)| *y = gelu_value(x));
}

#[inline(always)]
fn gelu_in_place(x: &mut [f32]) {
    x.iter_mut().for_each(|x| *x = gelu_value(*x));
}

/// `d *= GELU'(x)`, with `k` = phi's factor over sqrt 2.
#[inline(always)]
fn gelu_backward(d: &mut [f32], x: &[f32], k: f32) {
    for (d, &x) in d.iter_mut().zip(x) {
        let cdf = 0.5 * (1.0 + erf_fast(x * std::f32::consts::FRAC_1_SQRT_2));
        *d *= cdf + x * k * exp_nonpositive(-0.5 * x * x);
    }
}

#[derive(Debug)]
pub(crate) struct GeluBackward;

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
            .for_each(|(d, x)| gelu_backward_wide(d, x, k));
        let [parent] = ops.parents;
        if let Some(node) = parent {
            debug_assert_eq!(dx.layout().shape(), &shape);
            grads.register::<CpuBackend>(node.id, dx);
        }
    }
}

pub(crate) fn fused_gelu<const D: usize>(x: Tensor<Ad, D>) -> Tensor<Ad, D> {
    let x = primitive(x);
    let shape = x.primitive.layout().shape().clone();
    let xs = contiguous_f32(&x.primitive);
    // SAFETY: every chunk of y is written from its chunk of x.
    let [y] = unsafe {
        written_whole([xs.len()], |[y]| {
            y.par_chunks_mut(4096)
                .zip(xs.par_chunks(4096))
                .for_each(|(y, x)| gelu_forward_wide(y, x))
        })
    };
    let out = flex(y, shape.clone());
    record(GeluBackward, [&x], out, || (xs, shape))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The AVX2 build of the loops (where this CPU has AVX2) gives the bits of the
    /// default build.
    #[test]
    fn the_wide_build_gives_the_same_bits() {
        let x: Vec<f32> = (0..1003).map(|i| (i as f32 - 501.0) * 0.013).collect();
        let (mut plain, mut wider) = (vec![0f32; x.len()], vec![0f32; x.len()]);
        gelu_forward(&mut plain, &x);
        gelu_forward_wide(&mut wider, &x);
        assert!(plain
            .iter()
            .zip(&wider)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
        let k = 0.4;
        let (mut plain, mut wider) = (vec![1.5f32; x.len()], vec![1.5f32; x.len()]);
        gelu_backward(&mut plain, &x, k);
        gelu_backward_wide(&mut wider, &x, k);
        assert!(plain
            .iter()
            .zip(&wider)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
        // Against the definition: x Phi(x) at x = 1 is 0.841345.
        assert!((gelu_value(1.0) - 0.841_344_7).abs() < 1e-6);
    }
}
