//! A ViT's tokens from its patch embedding: the class token, then one token per patch
//! (the embedding's channels as its features), plus the position embedding; forward and
//! backward in one pass each. burn builds it from a transpose, a concatenation and a
//! broadcasting addition, whose backward copies strided views.

use super::cpu::{
    contiguous_f32, cpu_tensor, cpu_values, flex, primitive, record, same, written_whole,
};
use super::dispatch::{route, Route};
use crate::{CpuBackend, CpuTrainBackend as Ad};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::tensor::backend::Backend;
use burn::tensor::{Shape, Tensor};
use rayon::prelude::*;

/// `[cls; patches as tokens] + pos`: `patches` [B, C, h, w] (the patch embedding's
/// output), `cls` [1, 1, C], `pos` [1, 1 + h w, C]; the tokens [B, 1 + h w, C].
pub fn tokens<B: Backend>(
    patches: Tensor<B, 4>,
    cls: Tensor<B, 3>,
    pos: Tensor<B, 3>,
) -> Tensor<B, 3> {
    match route(patches) {
        Route::Train(p) => same(fused_tokens(p, same(cls), same(pos))),
        Route::Infer(p) => {
            let [b, c, h, w] = p.dims();
            let (cls, pos) = (cpu_values::<3>(same(cls)), cpu_values::<3>(same(pos)));
            let y = assemble(&cpu_values(p), &cls, &pos, [b, c, h * w]);
            cpu_tensor(y, Shape::new([b, 1 + h * w, c]))
        }
        Route::Burn(p) => tokens_unfused(p, cls, pos),
    }
}

/// [`tokens`] by burn's tensor operations (the reference the fused kernel is tested
/// against, and the path of every other backend).
pub fn tokens_unfused<B: Backend>(
    patches: Tensor<B, 4>,
    cls: Tensor<B, 3>,
    pos: Tensor<B, 3>,
) -> Tensor<B, 3> {
    let [b, c, h, w] = patches.dims();
    let patches = patches.reshape([b, c, h * w]).swap_dims(1, 2);
    Tensor::cat(vec![cls.expand([b, 1, c]), patches], 1) + pos
}

/// The tokens of `x` [B, C, P] as [B, 1 + P, C].
fn assemble(x: &[f32], cls: &[f32], pos: &[f32], [b, c, p]: [usize; 3]) -> Vec<f32> {
    let n = 1 + p;
    // SAFETY: each image writes its class token's row and its p patches' rows, c each.
    let [y] = unsafe {
        written_whole([b * n * c], |[y]| {
            y.par_chunks_mut(n * c)
                .zip(x.par_chunks(c * p))
                .for_each(|(y, x)| {
                    let (first, rest) = y.split_at_mut(c);
                    for ((y, a), q) in first.iter_mut().zip(cls).zip(pos) {
                        *y = a + q;
                    }
                    for (i, (row, pos)) in rest
                        .chunks_exact_mut(c)
                        .zip(pos[c..].chunks_exact(c))
                        .enumerate()
                    {
                        for (ch, (y, q)) in row.iter_mut().zip(pos).enumerate() {
                            *y = x[ch * p + i] + q;
                        }
                    }
                })
        })
    };
    y
}

#[derive(Debug)]
pub(crate) struct TokensBackward;

impl Backward<CpuBackend, 3> for TokensBackward {
    /// The patch embedding's dims [B, C, h, w].
    type State = [usize; 4];

    fn backward(self, ops: Ops<[usize; 4], 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [b, c, h, w] = ops.state;
        let (p, n) = (h * w, 1 + h * w);
        let dy = contiguous_f32(&grads.consume::<CpuBackend>(&ops.node));
        let [patches, cls, pos] = ops.parents;
        if let Some(node) = patches {
            // SAFETY: each image writes all of its c x p gradients.
            let [dx] = unsafe {
                written_whole([b * c * p], |[dx]| {
                    dx.par_chunks_mut(c * p)
                        .zip(dy.par_chunks(n * c))
                        .for_each(|(dx, dy)| {
                            for (ch, row) in dx.chunks_exact_mut(p).enumerate() {
                                for (i, v) in row.iter_mut().enumerate() {
                                    *v = dy[(1 + i) * c + ch];
                                }
                            }
                        })
                })
            };
            grads.register::<CpuBackend>(node.id, flex(dx, Shape::new([b, c, h, w])));
        }
        if cls.is_none() && pos.is_none() {
            return;
        }
        // The position embedding's gradient: the sum over the images, in image order; the
        // class token's, its first row.
        let mut dpos = vec![0f32; n * c];
        dpos.par_chunks_mut(4096).enumerate().for_each(|(k, d)| {
            for image in dy.chunks_exact(n * c) {
                let src = &image[k * 4096..][..d.len()];
                d.iter_mut().zip(src).for_each(|(d, s)| *d += s);
            }
        });
        if let Some(node) = cls {
            let dcls = dpos[..c].to_vec();
            grads.register::<CpuBackend>(node.id, flex(dcls, Shape::new([1, 1, c])));
        }
        if let Some(node) = pos {
            grads.register::<CpuBackend>(node.id, flex(dpos, Shape::new([1, n, c])));
        }
    }
}

fn fused_tokens(patches: Tensor<Ad, 4>, cls: Tensor<Ad, 3>, pos: Tensor<Ad, 3>) -> Tensor<Ad, 3> {
    let [b, c, h, w] = patches.dims();
    assert_eq!(cls.dims(), [1, 1, c], "the class token's shape");
    assert_eq!(
        pos.dims(),
        [1, 1 + h * w, c],
        "the position embedding's shape"
    );
    let (patches, cls, pos) = (primitive(patches), primitive(cls), primitive(pos));
    let x = contiguous_f32(&patches.primitive);
    let (cv, pv) = (
        contiguous_f32(&cls.primitive),
        contiguous_f32(&pos.primitive),
    );
    let y = assemble(&x, &cv, &pv, [b, c, h * w]);
    let out = flex(y, Shape::new([b, 1 + h * w, c]));
    record(TokensBackward, [&patches, &cls, &pos], out, || [b, c, h, w])
}
