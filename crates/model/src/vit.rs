//! Vision Transformer as timm's `VisionTransformer` (class token, learned position
//! embedding, pre-norm blocks with fused qkv, exact GELU, LayerNorm eps 1e-6, final norm,
//! class-token output). Field names follow timm's `state_dict` keys. Only the class token
//! leaves the encoder, so the last block computes the other tokens' keys and values alone
//! (the same output as timm's, without the work whose results it drops).

use crate::config::VitConfig;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Gelu, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::backend::Backend;
use burn::tensor::{Distribution, Tensor};
use liploc_kernels::{attention, conv2d, gelu, layer_norm, linear, tokens};

#[derive(Module, Debug)]
pub struct PatchEmbed<B: Backend> {
    pub proj: Conv2d<B>,
}

#[derive(Module, Debug)]
pub struct Attention<B: Backend> {
    pub qkv: Linear<B>,
    pub proj: Linear<B>,
    heads: usize,
}

#[derive(Module, Debug)]
pub struct Mlp<B: Backend> {
    pub fc1: Linear<B>,
    pub fc2: Linear<B>,
    act: Gelu,
}

#[derive(Module, Debug)]
pub struct Block<B: Backend> {
    pub norm1: LayerNorm<B>,
    pub attn: Attention<B>,
    pub norm2: LayerNorm<B>,
    pub mlp: Mlp<B>,
}

#[derive(Module, Debug)]
pub struct Vit<B: Backend> {
    pub cls_token: Param<Tensor<B, 3>>,
    pub pos_embed: Param<Tensor<B, 3>>,
    pub patch_embed: PatchEmbed<B>,
    pub blocks: Vec<Block<B>>,
    pub norm: LayerNorm<B>,
}

/// timm's ViT LayerNorm epsilon.
const LN_EPS: f64 = 1e-6;

fn norm<B: Backend>(width: usize, device: &B::Device) -> LayerNorm<B> {
    LayerNormConfig::new(width)
        .with_epsilon(LN_EPS)
        .init(device)
}

impl<B: Backend> Attention<B> {
    /// `[B, N, C]` -> `[B, Q, C]`: the first `queries` tokens' outputs.
    fn forward(&self, x: Tensor<B, 3>, queries: usize) -> Tensor<B, 3> {
        let h = self.heads;
        let out = attention(linear(&self.qkv, x), h, queries);
        linear(&self.proj, out)
    }
}

impl<B: Backend> Block<B> {
    /// `[B, N, C]` -> `[B, Q, C]`: the pre-norm block's output for the first `queries`
    /// tokens (all N enter its attention as keys and values).
    pub fn forward(&self, x: Tensor<B, 3>, queries: usize) -> Tensor<B, 3> {
        let n = x.dims()[1];
        let attended = self
            .attn
            .forward(layer_norm(&self.norm1, x.clone(), LN_EPS), queries);
        let x = if queries < n {
            x.narrow(1, 0, queries)
        } else {
            x
        } + attended;
        let hidden = linear(&self.mlp.fc1, layer_norm(&self.norm2, x.clone(), LN_EPS));
        x + linear(&self.mlp.fc2, gelu(hidden))
    }
}

/// The product FLOPs (2 m k n each) of one image's training step, forward and both
/// gradients, that the last block's class-token shortcut leaves out: what timm's last
/// block computes for the other tokens past their keys and values (their attention rows,
/// projection and MLP). The step benchmark adds them to its count to compare it with
/// PyTorch's.
pub fn class_token_savings(cfg: &VitConfig, input: [usize; 2]) -> u64 {
    let n = 1 + (input[0] / cfg.patch) * (input[1] / cfg.patch);
    let (others, c, hidden) = (
        (n - 1) as u64,
        cfg.width as u64,
        (cfg.width * cfg.mlp_ratio) as u64,
    );
    // proj, fc1 and fc2: the forward product and both gradients' on each other token.
    let linear = 3 * 2 * others * (c * c + 2 * c * hidden);
    // Per head, two forward products (scores, weighted values) and four backward ones (dV,
    // dP, dQ, dK), each 2 x others x n x Dh; over the heads, Dh sums to C.
    let attention = 6 * 2 * others * n as u64 * c;
    linear + attention
}

impl<B: Backend> Vit<B> {
    pub fn new(cfg: &VitConfig, input: [usize; 2], device: &B::Device) -> Self {
        let c = cfg.width;
        let tokens = 1 + (input[0] / cfg.patch) * (input[1] / cfg.patch);
        let blocks = (0..cfg.depth)
            .map(|_| Block {
                norm1: norm(c, device),
                attn: Attention {
                    qkv: LinearConfig::new(c, 3 * c).init(device),
                    proj: LinearConfig::new(c, c).init(device),
                    heads: cfg.heads,
                },
                norm2: norm(c, device),
                mlp: Mlp {
                    fc1: LinearConfig::new(c, c * cfg.mlp_ratio).init(device),
                    fc2: LinearConfig::new(c * cfg.mlp_ratio, c).init(device),
                    act: Gelu::new(),
                },
            })
            .collect();
        // timm initialises both with a truncated normal of std 0.02; a normal is close enough
        // for training from scratch, and pretrained weights replace them anyway.
        let init = |dims: [usize; 3]| {
            Param::from_tensor(Tensor::random(
                dims,
                Distribution::Normal(0.0, 0.02),
                device,
            ))
        };
        Vit {
            cls_token: init([1, 1, c]),
            pos_embed: init([1, tokens, c]),
            patch_embed: PatchEmbed {
                proj: Conv2dConfig::new([3, c], [cfg.patch, cfg.patch])
                    .with_stride([cfg.patch, cfg.patch])
                    .init(device),
            },
            blocks,
            norm: norm(c, device),
        }
    }

    /// [B, 3, H, W] -> [B, N, C]: the class token and the patches, position embedded.
    fn tokens(&self, x: Tensor<B, 4>) -> Tensor<B, 3> {
        let patches = conv2d(&self.patch_embed.proj, x); // [B, C, h, w]
        tokens(patches, self.cls_token.val(), self.pos_embed.val())
    }

    /// [B, 3, H, W] -> [B, width] (the class token after the final norm).
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 2> {
        let mut x = self.tokens(x);
        let [b, _, c] = x.dims();
        let (last, others) = self.blocks.split_last().expect("a ViT has blocks");
        for blk in others {
            let n = x.dims()[1];
            x = blk.forward(x, n);
        }
        // The class token alone past the last block's keys and values.
        let x = last.forward(x, 1);
        layer_norm(&self.norm, x, LN_EPS).reshape([b, c])
    }

    /// [`Vit::forward`] in timm's order: every token through every block and the final
    /// norm, then the class token (the reference the shortcut is tested against).
    pub fn forward_every_token(&self, x: Tensor<B, 4>) -> Tensor<B, 2> {
        let mut x = self.tokens(x);
        let [b, _, c] = x.dims();
        for blk in &self.blocks {
            let n = x.dims()[1];
            x = blk.forward(x, n);
        }
        let x = layer_norm(&self.norm, x, LN_EPS);
        x.narrow(1, 0, 1).reshape([b, c])
    }
}
