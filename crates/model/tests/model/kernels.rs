//! Every kernel against burn's own modules and tensor operations on the CPU training
//! backend, on random inputs: outputs, and the gradients of input and parameters under a
//! random upstream gradient (LayerNorm, BatchNorm and its ReLU / residual variants,
//! attention, Linear, GELU, conv2d, the ViT's tokens, max pooling); BatchNorm's running
//! statistics; the inference backend's forwards.

use burn::module::{AutodiffModule, Param};
use burn::nn::{BatchNormConfig, LayerNormConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Distribution, Tensor};
use liploc_kernels::{batch_norm, batch_norm_add_relu, batch_norm_relu, layer_norm};
use liploc_kernels::{CpuBackend, CpuTrainBackend as Ad};

pub(crate) fn close(a: Tensor<CpuBackend, 1>, b: Tensor<CpuBackend, 1>, tol: f32, what: &str) {
    let (a, b) = (
        a.into_data().to_vec::<f32>().unwrap(),
        b.into_data().to_vec::<f32>().unwrap(),
    );
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    let worst = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(
        worst <= tol * scale,
        "{what}: max difference {worst} (scale {scale})"
    );
}

pub(crate) fn flat<const D: usize>(t: Tensor<CpuBackend, D>) -> Tensor<CpuBackend, 1> {
    let n = t.shape().num_elements();
    t.reshape([n])
}

#[test]
fn layer_norm_matches_burn_in_values_and_gradients() {
    let device = Default::default();
    for (shape, eps) in [([2, 7, 48], 1e-6), ([3, 5, 33], 1e-5)] {
        let d = shape[2];
        let mut ln = LayerNormConfig::new(d)
            .with_epsilon(eps)
            .init::<Ad>(&device);
        // Not the initial ones and zeros, so that their gradients matter.
        ln.gamma = Param::from_tensor(Tensor::random([d], Distribution::Normal(1.0, 0.3), &device));
        ln.beta = Some(Param::from_tensor(Tensor::random(
            [d],
            Distribution::Normal(0.0, 0.3),
            &device,
        )));
        let x0 = Tensor::<Ad, 3>::random(shape, Distribution::Normal(0.5, 2.0), &device);
        let up = Tensor::<Ad, 3>::random(shape, Distribution::Normal(0.0, 1.0), &device);
        let run = |fused: bool| {
            let x = x0.clone().detach().require_grad();
            let y = if fused {
                layer_norm(&ln, x.clone(), eps)
            } else {
                ln.forward(x.clone())
            };
            let grads = (y.clone() * up.clone()).sum().backward();
            (
                y.inner(),
                x.grad(&grads).unwrap(),
                ln.gamma.val().grad(&grads).unwrap(),
                ln.beta.as_ref().unwrap().val().grad(&grads).unwrap(),
            )
        };
        let (a, b) = (run(true), run(false));
        close(flat(a.0), flat(b.0), 1e-5, "y");
        close(flat(a.1), flat(b.1), 1e-4, "dx");
        close(a.2, b.2, 1e-4, "dgamma");
        close(a.3, b.3, 1e-4, "dbeta");
    }
}

#[test]
fn batch_norm_matches_burn_in_values_gradients_and_running_statistics() {
    // Alone, followed by a ReLU, and with a residual added before the ReLU (fused into
    // one pass, the mask recomputed in the backward), against burn's module, add and relu.
    for (with_relu, with_residual) in [(false, false), (true, false), (true, true)] {
        batch_norm_against_burn(with_relu, with_residual);
    }
}

fn batch_norm_against_burn(with_relu: bool, with_residual: bool) {
    let device = Default::default();
    let c = 6;
    let make = || {
        let mut bn = BatchNormConfig::new(c).init::<Ad>(&device);
        bn.gamma = Param::from_tensor(Tensor::random([c], Distribution::Normal(1.0, 0.3), &device));
        bn.beta = Param::from_tensor(Tensor::random([c], Distribution::Normal(0.0, 0.3), &device));
        bn
    };
    let bn = make();
    let twin = bn.clone();
    let shape = [3, c, 5, 7];
    let x0 = Tensor::<Ad, 4>::random(shape, Distribution::Normal(-1.0, 3.0), &device);
    let up = Tensor::<Ad, 4>::random(shape, Distribution::Normal(0.0, 1.0), &device);
    let r0 = Tensor::<Ad, 4>::random(shape, Distribution::Normal(0.0, 1.0), &device);
    let run = |fused: bool, bn: &burn::nn::BatchNorm<Ad>| {
        let x = x0.clone().detach().require_grad();
        let r = r0.clone().detach().require_grad();
        let y = match (fused, with_relu, with_residual) {
            (true, false, _) => batch_norm(bn, x.clone()),
            (true, true, false) => batch_norm_relu(bn, x.clone()),
            (true, true, true) => batch_norm_add_relu(bn, x.clone(), r.clone()),
            (false, false, _) => bn.forward(x.clone()),
            (false, true, false) => relu(bn.forward(x.clone())),
            (false, true, true) => relu(bn.forward(x.clone()) + r.clone()),
        };
        let grads = (y.clone() * up.clone()).sum().backward();
        (
            y.inner(),
            x.grad(&grads).unwrap(),
            bn.gamma.val().grad(&grads).unwrap(),
            bn.beta.val().grad(&grads).unwrap(),
            r.grad(&grads),
        )
    };
    let (a, b) = (run(true, &bn), run(false, &twin));
    if with_relu {
        // The mask matters: a good share of the outputs (and their gradients) are cut.
        let y = a.0.clone().into_data().to_vec::<f32>().unwrap();
        let zeros = y.iter().filter(|&&v| v == 0.0).count() as f64 / y.len() as f64;
        assert!((0.2..0.8).contains(&zeros), "{zeros} of the outputs are 0");
    }
    close(flat(a.0), flat(b.0), 1e-5, "y");
    close(flat(a.1), flat(b.1), 1e-4, "dx");
    close(a.2, b.2, 1e-4, "dgamma");
    close(a.3, b.3, 1e-4, "dbeta");
    if with_residual {
        close(flat(a.4.unwrap()), flat(b.4.unwrap()), 1e-5, "dresidual");
    }
    close(
        bn.running_mean.value().inner(),
        twin.running_mean.value().inner(),
        1e-5,
        "running mean",
    );
    close(
        bn.running_var.value().inner(),
        twin.running_var.value().inner(),
        1e-5,
        "running var",
    );
}

#[test]
fn norms_on_the_inference_backend_match_burn() {
    // LayerNorm with a scale and shift that matter.
    let device = Default::default();
    let mut ln = LayerNormConfig::new(40).init::<CpuBackend>(&device);
    ln.gamma = Param::from_tensor(Tensor::random(
        [40],
        Distribution::Normal(1.0, 0.3),
        &device,
    ));
    ln.beta = Some(Param::from_tensor(Tensor::random(
        [40],
        Distribution::Normal(0.0, 0.3),
        &device,
    )));
    let x = Tensor::<CpuBackend, 3>::random([3, 5, 40], Distribution::Normal(0.5, 2.0), &device);
    close(
        flat(layer_norm(&ln, x.clone(), 1e-5)),
        flat(ln.forward(x)),
        1e-5,
        "LayerNorm inference",
    );

    // BatchNorm with running statistics away from (0, 1): two training-mode passes of
    // burn's own module move them, then the inference copy normalises with them.
    let mut bn = BatchNormConfig::new(6).init::<Ad>(&device);
    bn.gamma = Param::from_tensor(Tensor::random([6], Distribution::Normal(1.0, 0.3), &device));
    bn.beta = Param::from_tensor(Tensor::random([6], Distribution::Normal(0.0, 0.3), &device));
    for _ in 0..2 {
        let x = Tensor::<Ad, 4>::random([4, 6, 5, 7], Distribution::Normal(1.5, 3.0), &device);
        let _ = bn.forward(x);
    }
    let bn = bn.valid();
    let mean = bn.running_mean.value().into_data().to_vec::<f32>().unwrap();
    assert!(mean.iter().all(|m| m.abs() > 0.05), "running mean {mean:?}");
    let x = Tensor::<CpuBackend, 4>::random([2, 6, 5, 7], Distribution::Normal(1.0, 2.0), &device);
    let r = Tensor::<CpuBackend, 4>::random([2, 6, 5, 7], Distribution::Normal(0.0, 1.0), &device);
    let burn_y = bn.forward(x.clone());
    close(
        flat(batch_norm(&bn, x.clone())),
        flat(burn_y.clone()),
        1e-5,
        "BatchNorm inference",
    );
    close(
        flat(batch_norm_relu(&bn, x.clone())),
        flat(relu(burn_y.clone())),
        1e-5,
        "BatchNorm + ReLU inference",
    );
    close(
        flat(batch_norm_add_relu(&bn, x, r.clone())),
        flat(relu(burn_y + r)),
        1e-5,
        "BatchNorm + residual + ReLU inference",
    );
}

#[test]
fn attention_matches_burn_in_values_and_gradients() {
    use liploc_kernels::{attention, with_burn_modules};
    let device = Default::default();
    // (batch, tokens, width, heads): ViT-like, odd token counts, one head; every token
    // attending, the class token alone, and the first three.
    for (b, n, c, h) in [(2, 17, 24, 3), (3, 5, 16, 1), (1, 33, 32, 4)] {
        for q in [n, 1, 3] {
            let x0 =
                Tensor::<Ad, 3>::random([b, n, 3 * c], Distribution::Normal(0.0, 1.5), &device);
            let up = Tensor::<Ad, 3>::random([b, q, c], Distribution::Normal(0.0, 1.0), &device);
            let run = |fused: bool| {
                let x = x0.clone().detach().require_grad();
                // burn's tensor operations are the reference.
                let y = if fused {
                    attention(x.clone(), h, q)
                } else {
                    with_burn_modules(|| attention(x.clone(), h, q))
                };
                let grads = (y.clone() * up.clone()).sum().backward();
                (y.inner(), x.grad(&grads).unwrap())
            };
            let (a, r) = (run(true), run(false));
            assert_eq!(a.0.dims(), [b, q, c]);
            close(flat(a.0), flat(r.0), 1e-5, "attention");
            close(flat(a.1), flat(r.1), 1e-4, "d qkv");
            // Inference on the CPU takes the fused forward too.
            let xi = x0.clone().inner();
            let yi = attention(xi.clone(), h, q);
            close(
                flat(yi),
                flat(with_burn_modules(|| attention(xi, h, q))),
                1e-5,
                "inference",
            );
        }
    }
}

#[test]
fn linear_and_gelu_match_burn_in_values_and_gradients() {
    use burn::nn::LinearConfig;
    use liploc_kernels::{gelu, linear};
    let device = Default::default();
    // A 3-D input (tokens) and a 2-D one (pooled features), sizes off the SIMD widths.
    let l3 = LinearConfig::new(37, 53).init::<Ad>(&device);
    let x3 = Tensor::<Ad, 3>::random([3, 29, 37], Distribution::Normal(0.0, 2.0), &device);
    let up3 = Tensor::<Ad, 3>::random([3, 29, 53], Distribution::Normal(0.0, 1.0), &device);
    let run = |fused: bool| {
        let x = x3.clone().detach().require_grad();
        let y = if fused {
            gelu(linear(&l3, x.clone()))
        } else {
            burn::tensor::activation::gelu(l3.forward(x.clone()))
        };
        let grads = (y.clone() * up3.clone()).sum().backward();
        (
            y.inner(),
            x.grad(&grads).unwrap(),
            l3.weight.val().grad(&grads).unwrap(),
            l3.bias.as_ref().unwrap().val().grad(&grads).unwrap(),
        )
    };
    let (a, b) = (run(true), run(false));
    close(flat(a.0), flat(b.0), 1e-5, "gelu(linear)");
    close(flat(a.1), flat(b.1), 1e-4, "dx");
    close(flat(a.2), flat(b.2), 1e-4, "dW");
    close(a.3, b.3, 1e-4, "db");
    // Large enough to split the products across threads.
    let l2 = LinearConfig::new(300, 257).init::<Ad>(&device);
    let x2 = Tensor::<Ad, 2>::random([411, 300], Distribution::Normal(0.0, 1.0), &device);
    let g = |fused: bool| {
        let x = x2.clone().detach().require_grad();
        let y = if fused {
            linear(&l2, x.clone())
        } else {
            l2.forward(x.clone())
        };
        let grads = y.clone().powi_scalar(2).sum().backward();
        (
            y.inner(),
            x.grad(&grads).unwrap(),
            l2.weight.val().grad(&grads).unwrap(),
        )
    };
    let (a, b) = (g(true), g(false));
    close(flat(a.0), flat(b.0), 1e-5, "linear 2-D");
    close(flat(a.1), flat(b.1), 1e-4, "dx 2-D");
    close(flat(a.2), flat(b.2), 1e-4, "dW 2-D");
    // Inference on the CPU.
    let li = LinearConfig::new(37, 53).init::<CpuBackend>(&device);
    let xi = x3.clone().inner();
    close(
        flat(linear(&li, xi.clone())),
        flat(li.forward(xi.clone())),
        1e-5,
        "linear inference",
    );
    close(
        flat(gelu(xi.clone())),
        flat(burn::tensor::activation::gelu(xi)),
        1e-5,
        "gelu inference",
    );
}

#[test]
fn conv2d_matches_burn_in_values_and_gradients() {
    use burn::nn::conv::Conv2dConfig;
    use burn::nn::PaddingConfig2d;
    use liploc_kernels::conv2d;
    let device = Default::default();
    // (cin, cout, kernel, stride, padding, bias, input h x w): ResNet's 3x3, a 5x5 and a
    // one-column image at stride 1 (the output as large as the input), strided 3x3,
    // pointwise, strided pointwise, the 7x7 stem, and ViT's patch embedding, one image
    // per product; then a 3x3 and a strided pointwise with as many weights and as few
    // pixels as ResNet-50's last stage, which run the batch as one product.
    let cases = [
        (5, 7, 3, 1, 1, false, [9, 11]),
        (2, 3, 5, 1, 2, true, [6, 7]),
        (3, 2, 3, 1, 1, false, [4, 1]),
        (4, 6, 3, 2, 1, false, [10, 13]),
        (6, 8, 1, 1, 0, false, [7, 5]),
        (6, 8, 1, 2, 0, false, [7, 9]),
        (3, 4, 7, 2, 3, false, [16, 18]),
        (3, 10, 4, 4, 0, true, [12, 16]),
        (512, 128, 3, 1, 1, true, [5, 4]),
        (1024, 512, 1, 2, 0, false, [6, 5]),
    ];
    for (cin, cout, k, s, p, bias, [h, w]) in cases {
        let padding = if p == 0 {
            PaddingConfig2d::Valid
        } else {
            PaddingConfig2d::Explicit(p, p, p, p)
        };
        let conv = Conv2dConfig::new([cin, cout], [k, k])
            .with_stride([s, s])
            .with_padding(padding)
            .with_bias(bias)
            .init::<Ad>(&device);
        let x0 = Tensor::<Ad, 4>::random([3, cin, h, w], Distribution::Normal(0.0, 1.0), &device);
        let out = conv.forward(x0.clone()).dims();
        let up = Tensor::<Ad, 4>::random(out, Distribution::Normal(0.0, 1.0), &device);
        let run = |fused: bool| {
            let x = x0.clone().detach().require_grad();
            let y = if fused {
                conv2d(&conv, x.clone())
            } else {
                conv.forward(x.clone())
            };
            let grads = (y.clone() * up.clone()).sum().backward();
            let db = conv.bias.as_ref().map(|b| b.val().grad(&grads).unwrap());
            (
                y.inner(),
                x.grad(&grads).unwrap(),
                conv.weight.val().grad(&grads).unwrap(),
                db,
            )
        };
        let (a, b) = (run(true), run(false));
        let what = format!("{k}x{k} stride {s} pad {p}");
        assert_eq!(a.0.dims(), b.0.dims(), "{what}");
        close(flat(a.0), flat(b.0), 1e-5, &what);
        close(flat(a.1), flat(b.1), 1e-4, &format!("dx {what}"));
        close(flat(a.2), flat(b.2), 1e-4, &format!("dW {what}"));
        // A missing bias gradient fails here, rather than skipping the comparison.
        assert_eq!(a.3.is_some(), bias, "fused bias gradient present {what}");
        assert_eq!(b.3.is_some(), bias, "burn's bias gradient present {what}");
        if let (Some(x), Some(y)) = (a.3, b.3) {
            close(x, y, 1e-4, &format!("db {what}"));
        }
        // An input without a gradient (an encoder's first layer): the weight's alone.
        let weight_only = |fused: bool| {
            let y = if fused {
                conv2d(&conv, x0.clone().detach())
            } else {
                conv.forward(x0.clone().detach())
            };
            let grads = (y * up.clone()).sum().backward();
            conv.weight.val().grad(&grads).unwrap()
        };
        let dw = format!("dW without dx {what}");
        close(flat(weight_only(true)), flat(weight_only(false)), 1e-4, &dw);
        let inference = conv.valid();
        let xi = x0.clone().inner();
        close(
            flat(conv2d(&inference, xi.clone())),
            flat(inference.forward(xi)),
            1e-5,
            &format!("inference {what}"),
        );
    }
}

#[test]
fn token_assembly_matches_burn_in_values_and_gradients() {
    use liploc_kernels::{tokens, tokens_unfused};
    let device = Default::default();
    // (batch, width, patch grid): the second's position embedding (106 x 40) spans more
    // than one of the backward's blocks of 4096 sums.
    for (b, c, h, w) in [(2, 24, 3, 5), (3, 40, 7, 15), (1, 8, 1, 1)] {
        let n = 1 + h * w;
        let normal = |dims: [usize; 3]| {
            Tensor::<Ad, 3>::random(dims, Distribution::Normal(0.0, 1.0), &device)
        };
        let p0 = Tensor::<Ad, 4>::random([b, c, h, w], Distribution::Normal(0.0, 1.0), &device);
        let (cls0, pos0, up) = (normal([1, 1, c]), normal([1, n, c]), normal([b, n, c]));
        let run = |fused: bool| {
            let p = p0.clone().detach().require_grad();
            let cls = cls0.clone().detach().require_grad();
            let pos = pos0.clone().detach().require_grad();
            let y = if fused {
                tokens(p.clone(), cls.clone(), pos.clone())
            } else {
                tokens_unfused(p.clone(), cls.clone(), pos.clone())
            };
            let grads = (y.clone() * up.clone()).sum().backward();
            (
                y.inner(),
                p.grad(&grads).unwrap(),
                cls.grad(&grads).unwrap(),
                pos.grad(&grads).unwrap(),
            )
        };
        let (a, r) = (run(true), run(false));
        close(flat(a.0), flat(r.0), 1e-6, "tokens");
        close(flat(a.1), flat(r.1), 1e-6, "d patches");
        close(flat(a.2), flat(r.2), 1e-5, "d cls");
        close(flat(a.3), flat(r.3), 1e-5, "d pos");
        // Inference on the CPU takes the fused forward too.
        let (pi, ci, qi) = (
            p0.clone().inner(),
            cls0.clone().inner(),
            pos0.clone().inner(),
        );
        let yi = tokens(pi.clone(), ci.clone(), qi.clone());
        close(
            flat(yi),
            flat(tokens_unfused(pi, ci, qi)),
            1e-6,
            "inference",
        );
    }
}

#[test]
fn max_pooling_matches_burn_in_values_and_gradients() {
    use burn::nn::pool::MaxPool2dConfig;
    use burn::nn::PaddingConfig2d;
    use liploc_kernels::max_pool2d;
    let device = Default::default();
    // (input, kernel, stride, padding): a ResNet stem's pool on odd and even sizes, one
    // without padding, one with windows that overlap more.
    for (dims, k, s, p) in [
        ([2, 3, 9, 12], 3, 2, 1),
        ([1, 2, 8, 7], 3, 2, 1),
        ([2, 2, 6, 10], 2, 2, 0),
        ([1, 3, 7, 7], 3, 1, 1),
    ] {
        let pool = MaxPool2dConfig::new([k, k])
            .with_strides([s, s])
            .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
            .init();
        let x0 = Tensor::<Ad, 4>::random(dims, Distribution::Normal(0.0, 1.0), &device);
        let run = |fused: bool| {
            let x = x0.clone().detach().require_grad();
            let y = if fused {
                max_pool2d(&pool, x.clone())
            } else {
                pool.forward(x.clone())
            };
            let up = Tensor::<Ad, 4>::random(y.dims(), Distribution::Normal(0.0, 1.0), &device);
            let up = Tensor::from_data(up.into_data(), &device);
            (y.clone(), x, up)
        };
        let (ya, xa, up) = run(true);
        let (yb, xb, _) = run(false);
        assert_eq!(ya.dims(), yb.dims(), "{dims:?}");
        let ga = (ya.clone() * up.clone()).sum().backward();
        let gb = (yb.clone() * up).sum().backward();
        close(flat(ya.inner()), flat(yb.inner()), 0.0, "max pool");
        close(
            flat(xa.grad(&ga).unwrap()),
            flat(xb.grad(&gb).unwrap()),
            1e-6,
            "dx",
        );
        // Inference on the CPU takes the fused forward too.
        let xi = x0.clone().inner();
        close(
            flat(max_pool2d(&pool, xi.clone())),
            flat(pool.forward(xi)),
            0.0,
            "inference",
        );
    }
}
