//! 2-D max pooling (a ResNet's stem), forward with the index of each window's maximum
//! and backward by those indices, one image plane to a task. burn's pooling runs as a
//! 3-D pool over a reshaped view, its backward through a general scatter.

use super::conv::geometry::{inside, Phases};
use super::cpu::{
    contiguous_f32, cpu_tensor, cpu_values, flex, primitive, record, same, written_whole,
};
use super::dispatch::{route, Route};
use super::wide::wide;
use crate::{CpuBackend, CpuTrainBackend as Ad};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::nn::pool::MaxPool2d;
use burn::nn::PaddingConfig2d;
use burn::tensor::backend::Backend;
use burn::tensor::{Shape, Tensor};
use rayon::prelude::*;

/// `pool.forward(x)`; fused on the CPU backends for symmetric explicit padding, no
/// dilation and floor rounding (a ResNet's stem), burn's module elsewhere.
pub fn max_pool2d<B: Backend>(pool: &MaxPool2d, x: Tensor<B, 4>) -> Tensor<B, 4> {
    let Some(window) = Window::of(pool, x.dims()) else {
        return pool.forward(x);
    };
    match route(x) {
        Route::Train(x) => same(fused_max_pool(x, window)),
        Route::Infer(x) => {
            let (y, _) = pool_forward(&cpu_values(x), window, false);
            cpu_tensor(y, window.output_shape())
        }
        Route::Burn(x) => pool.forward(x),
    }
}

/// The pooling window over an input [N, C, H, W].
#[derive(Debug, Clone, Copy)]
pub(crate) struct Window {
    dims: [usize; 4],
    kernel: [usize; 2],
    stride: [usize; 2],
    pad: [usize; 2],
    out: [usize; 2],
}

impl Window {
    fn of(pool: &MaxPool2d, dims: [usize; 4]) -> Option<Window> {
        let pad = match pool.padding {
            PaddingConfig2d::Valid => [0, 0],
            PaddingConfig2d::Explicit(top, left, bottom, right)
                if top == bottom && left == right =>
            {
                [top, left]
            }
            _ => return None,
        };
        let (kernel, stride) = (pool.kernel_size, pool.stride);
        if pool.dilation != [1, 1] || pool.ceil_mode || stride.contains(&0) {
            return None;
        }
        let mut out = [0; 2];
        for i in 0..2 {
            let padded = dims[2 + i] + 2 * pad[i];
            // A window must hold one input value (PyTorch's rule: padding at most half
            // the kernel).
            if padded < kernel[i] || 2 * pad[i] > kernel[i] {
                return None;
            }
            out[i] = (padded - kernel[i]) / stride[i] + 1;
        }
        Some(Window {
            dims,
            kernel,
            stride,
            pad,
            out,
        })
    }

    fn output_shape(&self) -> Shape {
        let [n, c, _, _] = self.dims;
        Shape::new([n, c, self.out[0], self.out[1]])
    }
}

/// The pooled planes and, when `with_indices`, each output's maximum as an index into
/// its input plane (the first maximum in the window's row-major order; padding never
/// wins).
fn pool_forward(x: &[f32], win: Window, with_indices: bool) -> (Vec<f32>, Vec<u32>) {
    let [n, c, h, w] = win.dims;
    let ([oh, ow], [kh, kw], [sh, sw], [ph, pw]) = (win.out, win.kernel, win.stride, win.pad);
    // One output row at a time, the window's taps in row-major order, each tap over the
    // whole row: every output's running maximum is its own chain, so the row's outputs
    // proceed side by side (one output's nine taps in a row wait on each other). A
    // strided plane is split by phase first, so that a tap reads a contiguous run.
    let plane = |phases: &mut Phases, x: &[f32], y: &mut [f32], idx: &mut [u32]| {
        if sw > 1 {
            phases.split(x);
        }
        for oy in 0..oh {
            let best = &mut y[oy * ow..(oy + 1) * ow];
            let at = &mut idx[oy * ow..(oy + 1) * ow];
            best.fill(f32::NEG_INFINITY);
            // No tap yet: the first one an output sees is its maximum so far.
            at.fill(u32::MAX);
            for i in 0..kh {
                let Some(yy) = (oy * sh + i).checked_sub(ph).filter(|&yy| yy < h) else {
                    continue;
                };
                for j in 0..kw {
                    // The outputs whose tap (i, j) lies inside the image's columns.
                    let outs = inside(w, ow, sw, pw, j);
                    if outs.is_empty() {
                        continue;
                    }
                    let first = outs.start * sw + j - pw;
                    let values = if sw > 1 {
                        phases.run(yy, phases.offset(first), outs.len())
                    } else {
                        &x[yy * w + first..][..outs.len()]
                    };
                    let (at, first) = (&mut at[outs.clone()], (yy * w + first) as u32);
                    max_tap(&mut best[outs], at, values, first, sw as u32);
                }
            }
        }
    };
    let (ip, op) = (h * w, oh * ow);
    let planes = n * c;
    let mut indices = vec![0u32; if with_indices { planes * op } else { 0 }];
    let phases = || Phases::new(w, sw);
    // SAFETY: each plane writes all of its oh x ow outputs.
    let [y] = unsafe {
        written_whole([planes * op], |[y]| {
            let tasks = y.par_chunks_mut(op).zip(x.par_chunks(ip));
            if with_indices {
                tasks
                    .zip(indices.par_chunks_mut(op))
                    .for_each_init(phases, |p, ((y, x), i)| plane(p, x, y, i));
            } else {
                // The indices as scratch, one plane's per task.
                let init = || (phases(), vec![0u32; op]);
                tasks.for_each_init(init, |(p, i), (y, x)| plane(p, x, y, i));
            }
        })
    };
    (y, indices)
}

wide!(fn max_tap = max_tap_body(best: &mut [f32], at: &mut [u32], values: &[f32], first: u32, step: u32));

/// One tap over a run of outputs: output `o` sees `values[o]`, input index `first + o
/// step`. As PyTorch: the first maximum in the window's order wins, a NaN wins (and
/// propagates); selects rather than branches, so that the loop vectorises.
#[inline(always)]
fn max_tap_body(best: &mut [f32], at: &mut [u32], values: &[f32], first: u32, step: u32) {
    let mut index = first;
    for ((b, a), &v) in best.iter_mut().zip(at.iter_mut()).zip(values) {
        let wins = (v > *b) | v.is_nan() | (*a == u32::MAX);
        *b = if wins { v } else { *b };
        *a = if wins { index } else { *a };
        index = index.wrapping_add(step);
    }
}

#[derive(Debug)]
pub(crate) struct MaxPoolBackward;

impl Backward<CpuBackend, 1> for MaxPoolBackward {
    type State = (Window, Vec<u32>);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (win, indices) = ops.state;
        let dy = contiguous_f32(&grads.consume::<CpuBackend>(&ops.node));
        let [n, c, h, w] = win.dims;
        let (ip, op) = (h * w, win.out[0] * win.out[1]);
        let mut dx = vec![0f32; n * c * ip];
        // Each output's gradient to its maximum; the planes are apart, so each is one
        // task's, summed in output order.
        dx.par_chunks_mut(ip)
            .zip(dy.par_chunks(op).zip(indices.par_chunks(op)))
            .for_each(|(dx, (dy, idx))| {
                for (&g, &i) in dy.iter().zip(idx) {
                    dx[i as usize] += g;
                }
            });
        let [parent] = ops.parents;
        if let Some(node) = parent {
            grads.register::<CpuBackend>(node.id, flex(dx, Shape::new(win.dims)));
        }
    }
}

fn fused_max_pool(x: Tensor<Ad, 4>, win: Window) -> Tensor<Ad, 4> {
    let x = primitive(x);
    let xs = contiguous_f32(&x.primitive);
    let (y, indices) = pool_forward(&xs, win, true);
    let out = flex(y, win.output_shape());
    record(MaxPoolBackward, [&x], out, || (win, indices))
}

#[cfg(test)]
mod tests {
    use super::{pool_forward, Window};

    #[test]
    fn the_first_maximum_in_window_order_wins_and_a_nan_wins() {
        // 3x3 windows at stride 2 with padding 1 over a 4x4 plane (hand-computed):
        // (0,0) sees 1 5 / 2 0 -> 5 at 1; (0,1) sees 5 5 0 / 0 0 0 / .. -> the first 5, at
        // 1; (1,0) sees 2 0 / 0 0 / 7 7 -> the first 7, at 12; (1,1) holds the NaN at 10.
        let rows = [
            [1.0, 5.0, 5.0, 0.0],
            [2.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, f32::NAN, 0.0],
            [7.0, 7.0, 0.0, 0.0],
        ];
        let x = rows.concat();
        let win = Window {
            dims: [1, 1, 4, 4],
            kernel: [3, 3],
            stride: [2, 2],
            pad: [1, 1],
            out: [2, 2],
        };
        let (y, at) = pool_forward(&x, win, true);
        assert_eq!(&y[..3], [5.0, 5.0, 7.0]);
        assert!(y[3].is_nan(), "{y:?}");
        assert_eq!(at, [1, 1, 12, 10]);
        // Without indices (inference), the same values.
        let (y, at) = pool_forward(&x, win, false);
        assert_eq!(&y[..3], [5.0, 5.0, 7.0]);
        assert!(y[3].is_nan() && at.is_empty());
    }
}
