//! The fused kernels' count of product FLOPs against hand-computed counts. A binary of its
//! own with a single test: the count is process-wide, and other tests in the same process
//! would add to it while this one reads it.

use burn::nn::conv::Conv2dConfig;
use burn::nn::LinearConfig;
use burn::tensor::{Distribution, Tensor};
use liploc_kernels::{conv2d, linear, product_flops};
use liploc_model::vit::{class_token_savings, Vit};
use liploc_model::{Backbone, CpuTrainBackend as Ad, ModelConfig};

/// The products `f` runs, as the counter sees them.
fn counted(f: impl FnOnce()) -> u64 {
    let before = product_flops();
    f();
    product_flops() - before
}

#[test]
fn products_count_two_m_k_n_each_and_bias_gradients_nothing() {
    let device = Default::default();
    // Linear 37 -> 53 on 3 x 29 tokens: forward x W, backward dy W^T and x^T dy, each
    // 2 * 87 * 37 * 53; the bias's gradient (a sum) is not a product.
    let l = LinearConfig::new(37, 53).init::<Ad>(&device);
    let x = Tensor::<Ad, 3>::random([3, 29, 37], Distribution::Normal(0.0, 1.0), &device);
    let forward = counted(|| drop(linear(&l, x.clone())));
    assert_eq!(forward, 2 * 87 * 37 * 53);
    let both = counted(|| {
        let x = x.clone().require_grad();
        let grads = linear(&l, x.clone()).sum().backward();
        assert!(x.grad(&grads).is_some());
    });
    assert_eq!(both, 3 * 2 * 87 * 37 * 53);
    // A patch embedding (3 -> 8 channels, 4x4 stride 4) on 2 images of 8 x 12: 6 patches
    // of 48 inputs per image. The input wants no gradient, so the backward is the weight's
    // product alone: forward and backward 2 * 8 * 48 * 12 each.
    let conv = Conv2dConfig::new([3, 8], [4, 4])
        .with_stride([4, 4])
        .init::<Ad>(&device);
    let img = Tensor::<Ad, 4>::random([2, 3, 8, 12], Distribution::Normal(0.0, 1.0), &device);
    let patches = counted(|| {
        let grads = conv2d(&conv, img.clone()).sum().backward();
        assert!(conv.weight.val().grad(&grads).is_some());
    });
    assert_eq!(patches, 2 * (2 * 8 * 48 * 12));
    // A ViT's step with the last block on the class token alone does, per image, the
    // shortcut's computed savings less than the same step over every token.
    let Backbone::Vit(v) = ModelConfig::new("vit_demo").unwrap().backbone else {
        unreachable!()
    };
    let vit = Vit::<Ad>::new(&v, [16, 24], &device);
    let x = Tensor::<Ad, 4>::random([3, 3, 16, 24], Distribution::Normal(0.0, 1.0), &device);
    let step = |shortcut: bool| {
        counted(|| {
            let y = if shortcut {
                vit.forward(x.clone())
            } else {
                vit.forward_every_token(x.clone())
            };
            let grads = y.sum().backward();
            assert!(vit.cls_token.val().grad(&grads).is_some());
        })
    };
    let saved = step(false) - step(true);
    assert_eq!(saved, 3 * class_token_savings(&v, [16, 24]));
}
