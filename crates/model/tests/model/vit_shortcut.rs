//! The ViT's class-token shortcut through its last block against every token's path,
//! with the fused kernels and with burn's modules.

use super::kernels::{close, flat};
use burn::module::Param;
use burn::tensor::{Distribution, Tensor};
use liploc_model::CpuTrainBackend as Ad;

#[test]
fn the_class_token_alone_through_the_last_block_changes_no_value_or_gradient() {
    use liploc_kernels::with_burn_modules;
    use liploc_model::config::Backbone;
    use liploc_model::vit::Vit;
    let device = Default::default();
    // Two blocks: one over every token, then the last one (4 heads, width 64).
    let Backbone::Vit(v) = liploc_model::ModelConfig::new("vit_demo").unwrap().backbone else {
        unreachable!()
    };
    assert_eq!(v.depth, 2);
    let vit = Vit::<Ad>::new(&v, [16, 24], &device);
    let x = Tensor::<Ad, 4>::random([3, 3, 16, 24], Distribution::Normal(0.0, 1.0), &device);
    let up = Tensor::<Ad, 2>::random([3, v.width], Distribution::Normal(0.0, 1.0), &device);
    let run = |shortcut: bool| {
        let y = if shortcut {
            vit.forward(x.clone())
        } else {
            vit.forward_every_token(x.clone())
        };
        let grads = (y.clone() * up.clone()).sum().backward();
        let (first, last) = (&vit.blocks[0], &vit.blocks[1]);
        let g = |p: &Param<Tensor<Ad, 2>>| flat(p.val().grad(&grads).unwrap());
        let g1 = |p: &Param<Tensor<Ad, 1>>| flat(p.val().grad(&grads).unwrap());
        let g3 = |p: &Param<Tensor<Ad, 3>>| flat(p.val().grad(&grads).unwrap());
        let conv = flat(vit.patch_embed.proj.weight.val().grad(&grads).unwrap());
        let named = vec![
            ("cls token", g3(&vit.cls_token)),
            ("position embedding", g3(&vit.pos_embed)),
            ("patch embedding", conv),
            ("first qkv", g(&first.attn.qkv.weight)),
            ("first fc2", g(&first.mlp.fc2.weight)),
            ("last qkv", g(&last.attn.qkv.weight)),
            ("last qkv bias", g1(last.attn.qkv.bias.as_ref().unwrap())),
            ("last proj", g(&last.attn.proj.weight)),
            ("last fc1", g(&last.mlp.fc1.weight)),
            ("last norm1", g1(&last.norm1.gamma)),
            ("final norm", g1(&vit.norm.gamma)),
        ];
        (y.inner(), named)
    };
    for burn_modules in [false, true] {
        let ((ys, gs), (yf, gf)) = if burn_modules {
            with_burn_modules(|| (run(true), run(false)))
        } else {
            (run(true), run(false))
        };
        close(flat(ys), flat(yf), 1e-5, "embedding");
        for ((what, a), (_, b)) in gs.into_iter().zip(gf) {
            close(a, b, 1e-4, what);
        }
    }
}
