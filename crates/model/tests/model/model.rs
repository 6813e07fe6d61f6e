//! Parameter counts against timm's, losses against direct computation, and weight import
//! against an independent plain-Rust ViT.

use burn::tensor::{Tensor, TensorData};
use liploc_core::rng::Rng;
use liploc_model::config::Backbone;
use liploc_model::model::LipLoc;
use liploc_model::resnet::ResNet;
use liploc_model::vit::Vit;
use liploc_model::weights::{load_from, named_tensors, to_safetensors, TensorSource};
use liploc_model::{loss, CpuBackend as B, ModelConfig};
use std::collections::HashMap;

fn trainable<M: burn::module::Module<B>>(m: &M) -> usize {
    let (t, _) = named_tensors::<B, M>(m);
    t.iter()
        .filter(|(k, _)| !k.contains("running_") && k.as_str() != "logit_scale")
        .map(|(_, v)| v.data.len())
        .sum()
}

#[test]
fn parameter_counts_equal_timm() {
    let dev = Default::default();
    // ViT-S pair as the release wires it: two timm vit_small_patch16_224 (21,665,664 each
    // without classifier), two Linear(384 -> 2048) and two projection heads. All counts
    // here equal timm 1.0.31's `create_model(name, num_classes=0)` (scripts/torch-parity).
    let cfg = ModelConfig::new("vit_small_patch16_224").unwrap();
    let m = LipLoc::<B>::new(&cfg, &dev);
    assert_eq!(trainable(&m), 46_089_984);
    assert_eq!(trainable(&m.encoder_camera.model_vit.unwrap()), 21_665_664);
    let vit = |name: &str| match Backbone::by_name(name).unwrap() {
        Backbone::Vit(v) => trainable(&Vit::<B>::new(&v, [224, 224], &dev)),
        _ => unreachable!(),
    };
    assert_eq!(vit("vit_tiny_patch16_224"), 5_524_416);
    assert_eq!(vit("vit_base_patch16_224"), 85_798_656);
    // timm resnet50 without its fc: 23,508,032.
    let Backbone::Resnet(r) = Backbone::by_name("resnet50").unwrap() else {
        unreachable!()
    };
    let resnet = ResNet::<B>::new(&r, &dev);
    assert_eq!(trainable(&resnet), 23_508_032);
    // the ResNet-50 pair: pooled 2048-d features straight into the heads
    let pair = LipLoc::<B>::new(&ModelConfig::new("resnet50").unwrap(), &dev);
    assert_eq!(trainable(&pair), 48_197_760);
    let (names, bns) = named_tensors::<B, _>(&resnet);
    assert!(names.contains_key("layer1.0.downsample.0.weight"));
    assert!(names.contains_key("layer4.2.bn3.running_var"));
    assert_eq!(bns.len(), 53);
}

fn t2(rows: &[[f32; 2]]) -> Tensor<B, 2> {
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    Tensor::from_data(TensorData::new(flat, [rows.len(), 2]), &Default::default())
}

fn scalar(t: Tensor<B, 1>) -> f64 {
    t.into_data().to_vec::<f32>().unwrap()[0] as f64
}

fn log_softmax_row(r: &[f64]) -> Vec<f64> {
    let m = r.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let z = r.iter().map(|v| (v - m).exp()).sum::<f64>().ln() + m;
    r.iter().map(|v| v - z).collect()
}

#[test]
fn multi_positive_infonce_equals_direct_computation() {
    // Rows 0 and 1 are one place (positives of each other), row 2 another: row 0's
    // target is (1/2, 1/2, 0), row 2's (0, 0, 1); the same for the columns.
    let l = [[1.0f32, 0.0], [0.6, 0.8], [-0.5, 0.5]];
    let c = [[0.9f32, 0.1], [0.0, 1.0], [-1.0, 0.2]];
    let s = 2.5f64;
    let positive = [[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let dot = |a: &[f32; 2], b: &[f32; 2]| (a[0] * b[0] + a[1] * b[1]) as f64;
    let direction = |logit: &dyn Fn(usize, usize) -> f64| {
        (0..3)
            .map(|i| {
                let row: Vec<f64> = (0..3).map(|j| logit(i, j)).collect();
                let ls = log_softmax_row(&row);
                let count: f64 = positive[i].iter().sum();
                (0..3).map(|j| -positive[i][j] / count * ls[j]).sum::<f64>()
            })
            .sum::<f64>()
            / 3.0
    };
    let l2c = direction(&|i, j| s * dot(&l[i], &c[j]));
    let c2l = direction(&|i, j| s * dot(&l[j], &c[i]));
    let expected = (l2c + c2l) / 2.0;
    let dev = Default::default();
    let scale = Tensor::<B, 1>::from_floats([s as f32], &dev);
    let mask = Tensor::<B, 2>::from_data(
        TensorData::new(
            positive
                .iter()
                .flatten()
                .map(|&v| v as f32)
                .collect::<Vec<_>>(),
            [3, 3],
        ),
        &dev,
    );
    let got = scalar(loss::infonce_multi_positive(
        t2(&l),
        t2(&c),
        scale.clone(),
        mask,
    ));
    assert!(
        (got - expected).abs() < 1e-5,
        "multi-positive {got} vs {expected}"
    );
    // With the diagonal alone it is InfoNCE.
    let eye = Tensor::<B, 2>::eye(3, &dev);
    let one = scalar(loss::infonce_multi_positive(
        t2(&l),
        t2(&c),
        scale.clone(),
        eye,
    ));
    let plain = scalar(loss::infonce(t2(&l), t2(&c), scale));
    assert!((one - plain).abs() < 1e-6, "{one} vs {plain}");
    assert!((got - plain).abs() > 1e-3, "the positives change the loss");
}

#[test]
fn losses_equal_direct_computation() {
    let l = [[1.0f32, 0.0], [0.6, 0.8], [-0.5, 0.5]];
    let c = [[0.9f32, 0.1], [0.0, 1.0], [-1.0, 0.2]];
    let s = 2.5f64;
    let dot = |a: &[f32; 2], b: &[f32; 2]| (a[0] * b[0] + a[1] * b[1]) as f64;
    let logits: Vec<Vec<f64>> = l
        .iter()
        .map(|li| c.iter().map(|cj| s * dot(li, cj)).collect())
        .collect();
    let logits_t: Vec<Vec<f64>> = (0..3)
        .map(|j| (0..3).map(|i| logits[i][j]).collect())
        .collect();
    // InfoNCE: mean over rows of -log softmax at the diagonal, both directions.
    let ce = |m: &Vec<Vec<f64>>| (0..3).map(|i| -log_softmax_row(&m[i])[i]).sum::<f64>() / 3.0;
    let expected = (ce(&logits) + ce(&logits_t)) / 2.0;
    let scale = Tensor::<B, 1>::from_floats([s as f32], &Default::default());
    let got = scalar(loss::infonce(t2(&l), t2(&c), scale.clone()));
    assert!((got - expected).abs() < 1e-5, "infonce {got} vs {expected}");

    // Soft CLIP, transcribed from the release with its temperature T (here 0.4, so that
    // T != 1 tells the two uses apart): logits = L C^T / T,
    // targets = softmax(((C C^T + L L^T) / 2) * T) row-wise.
    let temperature = 1.0 / s;
    let targets: Vec<Vec<f64>> = (0..3)
        .map(|i| {
            let row: Vec<f64> = (0..3)
                .map(|j| (dot(&c[i], &c[j]) + dot(&l[i], &l[j])) / 2.0 * temperature)
                .collect();
            log_softmax_row(&row).iter().map(|v| v.exp()).collect()
        })
        .collect();
    let soft = |m: &Vec<Vec<f64>>, t: &dyn Fn(usize, usize) -> f64| {
        (0..3)
            .map(|i| {
                let ls = log_softmax_row(&m[i]);
                (0..3).map(|j| -t(i, j) * ls[j]).sum::<f64>()
            })
            .collect::<Vec<f64>>()
    };
    let a = soft(&logits, &|i, j| targets[i][j]);
    let b = soft(&logits_t, &|i, j| targets[j][i]);
    let expected = (0..3).map(|i| (a[i] + b[i]) / 2.0).sum::<f64>() / 3.0;
    let got = scalar(loss::soft_clip(t2(&l), t2(&c), scale));
    assert!(
        (got - expected).abs() < 1e-5,
        "soft-clip {got} vs {expected}"
    );

    // Triplet with negatives = the next row.
    let nl = [l[1], l[2], l[0]];
    let nc = [c[1], c[2], c[0]];
    let dist = |a: &[f32; 2], b: &[f32; 2]| {
        (((a[0] - b[0] + 1e-6) as f64).powi(2) + ((a[1] - b[1] + 1e-6) as f64).powi(2)).sqrt()
    };
    let hinge = |x: f64| x.max(0.0);
    let l2c = (0..3)
        .map(|i| hinge(dist(&l[i], &c[i]) - dist(&l[i], &nc[i]) + 0.2))
        .sum::<f64>()
        / 3.0;
    let c2l = (0..3)
        .map(|i| hinge(dist(&c[i], &l[i]) - dist(&c[i], &nl[i]) + 0.2))
        .sum::<f64>()
        / 3.0;
    let got = scalar(loss::triplet(t2(&l), t2(&c), t2(&nl), t2(&nc), 0.2));
    assert!((got - (l2c + c2l) / 2.0).abs() < 1e-5, "triplet {got}");
}

// ---- an independent ViT forward in plain f64, on timm-named weights ----

fn erf(x: f64) -> f64 {
    // Abramowitz and Stegun 7.1.26 (|error| < 1.5e-7).
    let t = 1.0 / (1.0 + 0.3275911 * x.abs());
    let y = 1.0
        - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t
            + 0.254829592)
            * t
            * (-x * x).exp();
    if x >= 0.0 {
        y
    } else {
        -y
    }
}

struct W<'a>(&'a HashMap<String, (Vec<usize>, Vec<f32>)>);

impl W<'_> {
    fn get(&self, k: &str) -> Vec<f64> {
        self.0[k].1.iter().map(|&v| v as f64).collect()
    }
    fn linear(&self, name: &str, x: &[f64], out: usize) -> Vec<f64> {
        let (w, b) = (
            self.get(&format!("{name}.weight")),
            self.get(&format!("{name}.bias")),
        );
        let inp = x.len();
        (0..out)
            .map(|o| b[o] + (0..inp).map(|i| w[o * inp + i] * x[i]).sum::<f64>())
            .collect()
    }
    fn ln(&self, name: &str, x: &[f64]) -> Vec<f64> {
        let (w, b) = (
            self.get(&format!("{name}.weight")),
            self.get(&format!("{name}.bias")),
        );
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        x.iter()
            .enumerate()
            .map(|(i, v)| (v - mean) / (var + 1e-6).sqrt() * w[i] + b[i])
            .collect()
    }
}

#[allow(clippy::too_many_arguments)] // the ViT's shape, spelled out for the reference
fn reference_vit(
    w: &W,
    img: &[f64],
    h: usize,
    wd: usize,
    patch: usize,
    c: usize,
    depth: usize,
    heads: usize,
) -> Vec<f64> {
    let (ph, pw) = (h / patch, wd / patch);
    let conv_w = w.get("patch_embed.proj.weight");
    let conv_b = w.get("patch_embed.proj.bias");
    let mut tokens = vec![w.get("cls_token")];
    for py in 0..ph {
        for px in 0..pw {
            let t: Vec<f64> = (0..c)
                .map(|o| {
                    let mut s = conv_b[o];
                    for ch in 0..3 {
                        for ky in 0..patch {
                            for kx in 0..patch {
                                s += conv_w[((o * 3 + ch) * patch + ky) * patch + kx]
                                    * img[(ch * h + py * patch + ky) * wd + px * patch + kx];
                            }
                        }
                    }
                    s
                })
                .collect();
            tokens.push(t);
        }
    }
    let pos = w.get("pos_embed");
    for (i, t) in tokens.iter_mut().enumerate() {
        for (j, v) in t.iter_mut().enumerate() {
            *v += pos[i * c + j];
        }
    }
    let n = tokens.len();
    let dh = c / heads;
    for d in 0..depth {
        let p = format!("blocks.{d}");
        let normed: Vec<Vec<f64>> = tokens
            .iter()
            .map(|t| w.ln(&format!("{p}.norm1"), t))
            .collect();
        let qkv: Vec<Vec<f64>> = normed
            .iter()
            .map(|t| w.linear(&format!("{p}.attn.qkv"), t, 3 * c))
            .collect();
        let mut attn_out = vec![vec![0.0; c]; n];
        for hd in 0..heads {
            for i in 0..n {
                let q = &qkv[i][hd * dh..(hd + 1) * dh];
                let scores: Vec<f64> = (0..n)
                    .map(|j| {
                        q.iter()
                            .zip(&qkv[j][c + hd * dh..c + (hd + 1) * dh])
                            .map(|(a, b)| a * b)
                            .sum::<f64>()
                            / (dh as f64).sqrt()
                    })
                    .collect();
                let m = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = scores.iter().map(|s| (s - m).exp()).collect();
                let z: f64 = e.iter().sum();
                for j in 0..n {
                    for k in 0..dh {
                        attn_out[i][hd * dh + k] += e[j] / z * qkv[j][2 * c + hd * dh + k];
                    }
                }
            }
        }
        for i in 0..n {
            let proj = w.linear(&format!("{p}.attn.proj"), &attn_out[i], c);
            for k in 0..c {
                tokens[i][k] += proj[k];
            }
            let hidden: Vec<f64> = w
                .linear(
                    &format!("{p}.mlp.fc1"),
                    &w.ln(&format!("{p}.norm2"), &tokens[i]),
                    4 * c,
                )
                .iter()
                .map(|&x| 0.5 * x * (1.0 + erf(x / std::f64::consts::SQRT_2)))
                .collect();
            let out = w.linear(&format!("{p}.mlp.fc2"), &hidden, c);
            for k in 0..c {
                tokens[i][k] += out[k];
            }
        }
    }
    w.ln("norm", &tokens[0])
}

#[test]
fn timm_checkpoint_import_matches_an_independent_forward_and_round_trips() {
    let dev = Default::default();
    let mut cfg = ModelConfig::new("vit_nano").unwrap();
    cfg.camera_input = [16, 24];
    cfg.lidar_input = [16, 24];
    // Two blocks: one over every token, the last over the class token alone.
    if let Backbone::Vit(v) = &mut cfg.backbone {
        v.depth = 2;
    }
    let Backbone::Vit(v) = cfg.backbone.clone() else {
        unreachable!()
    };
    // A timm-style checkpoint written by the test: timm key names, PyTorch layouts.
    let shapes: Vec<(String, Vec<usize>)> = {
        let c = v.width;
        let mut s = vec![
            ("cls_token".to_string(), vec![1, 1, c]),
            ("pos_embed".to_string(), vec![1, 1 + 2 * 3, c]),
            ("patch_embed.proj.weight".to_string(), vec![c, 3, 8, 8]),
            ("patch_embed.proj.bias".to_string(), vec![c]),
            ("norm.weight".to_string(), vec![c]),
            ("norm.bias".to_string(), vec![c]),
            ("head.weight".to_string(), vec![10, c]), // a classifier the encoder does not use
        ];
        for d in 0..v.depth {
            for (n, sh) in [
                ("norm1.weight", vec![c]),
                ("norm1.bias", vec![c]),
                ("attn.qkv.weight", vec![3 * c, c]),
                ("attn.qkv.bias", vec![3 * c]),
                ("attn.proj.weight", vec![c, c]),
                ("attn.proj.bias", vec![c]),
                ("norm2.weight", vec![c]),
                ("norm2.bias", vec![c]),
                ("mlp.fc1.weight", vec![4 * c, c]),
                ("mlp.fc1.bias", vec![4 * c]),
                ("mlp.fc2.weight", vec![c, 4 * c]),
                ("mlp.fc2.bias", vec![c]),
            ] {
                s.push((format!("blocks.{d}.{n}"), sh));
            }
        }
        s
    };
    let mut rng = Rng::new(42);
    let mut file_tensors: HashMap<String, (Vec<usize>, Vec<f32>)> = HashMap::new();
    for (k, s) in &shapes {
        let n: usize = s.iter().product();
        let base = if k.contains("norm") && k.ends_with("weight") {
            1.0
        } else {
            0.0
        };
        file_tensors.insert(
            k.clone(),
            (
                s.clone(),
                (0..n).map(|_| base + 0.2 * rng.normal() as f32).collect(),
            ),
        );
    }
    let bytes_owned: Vec<(String, Vec<usize>, Vec<u8>)> = file_tensors
        .iter()
        .map(|(k, (s, d))| {
            (
                k.clone(),
                s.clone(),
                d.iter().flat_map(|v| v.to_le_bytes()).collect(),
            )
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bytes_owned
        .iter()
        .map(|(k, s, b)| {
            (
                k.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .unwrap(),
            )
        })
        .collect();
    let file = safetensors::serialize(views, None).unwrap();

    let model = LipLoc::<B>::new(&cfg, &dev);
    let source = TensorSource::from_safetensors(&file).unwrap();
    let (model, report) = load_from(model, &source, "encoder_camera.model.", "");
    assert!(report.is_complete(), "{}", report.problems());
    assert_eq!(report.loaded, shapes.len() - 1);
    assert_eq!(report.unused, vec!["head.weight".to_string()]);

    let img: Vec<f32> = (0..3 * 16 * 24)
        .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
        .collect();
    let x = Tensor::<B, 4>::from_data(TensorData::new(img.clone(), [1, 3, 16, 24]), &dev);
    let vit_features = |m: &LipLoc<B>| -> Vec<f32> {
        let vit = m.encoder_camera.model_vit.as_ref().unwrap();
        vit.forward(x.clone()).into_data().to_vec().unwrap()
    };
    let ours = vit_features(&model);
    let reference = reference_vit(
        &W(&file_tensors),
        &img.iter().map(|&v| v as f64).collect::<Vec<_>>(),
        16,
        24,
        8,
        v.width,
        v.depth,
        v.heads,
    );
    for (a, b) in ours.iter().zip(&reference) {
        assert!((*a as f64 - b).abs() < 1e-4, "{a} vs {b}");
    }

    // The same timm checkpoint as a torch.save archive imports to the same outputs.
    let entries: Vec<liploc_pth::Entry<'_>> = file_tensors
        .iter()
        .map(|(k, (s, d))| liploc_pth::Entry {
            name: k,
            shape: s,
            values: liploc_pth::Values::F32(d),
        })
        .collect();
    let pth = liploc_pth::write_state_dict(&entries, "vit", &[]).unwrap();
    let (from_pth, report) = load_from(
        LipLoc::<B>::new(&cfg, &dev),
        &TensorSource::from_bytes(&pth).unwrap(),
        "encoder_camera.model.",
        "",
    );
    assert!(report.is_complete(), "{}", report.problems());
    assert_eq!(vit_features(&from_pth), ours);

    // The whole model exported under release names and imported into a fresh one gives
    // identical embeddings.
    let exported = to_safetensors::<B, _>(&model, &[], HashMap::new());
    let fresh = LipLoc::<B>::new(&cfg, &dev);
    let (fresh, report) = load_from(
        fresh,
        &TensorSource::from_safetensors(&exported).unwrap(),
        "",
        "",
    );
    assert!(
        report.is_complete() && report.unused.is_empty(),
        "{}",
        report.problems()
    );
    let a: Vec<f32> = model
        .embed_camera(x.clone(), true)
        .into_data()
        .to_vec()
        .unwrap();
    let b: Vec<f32> = fresh.embed_camera(x, true).into_data().to_vec().unwrap();
    assert_eq!(a, b);
    let keys: Vec<String> = TensorSource::from_safetensors(&exported)
        .unwrap()
        .keys()
        .cloned()
        .collect();
    assert!(keys.contains(&"encoder_camera.model.blocks.0.attn.qkv.weight".to_string()));
    assert!(keys.contains(&"projection_lidar.layer_norm.weight".to_string()));
    assert!(keys.contains(&"encoder_lidar.fc.bias".to_string()));

    // A checkpoint with the wrong shapes is reported, not loaded.
    let mut wrong = cfg.clone();
    wrong.camera_input = [24, 24];
    let (_, report) = load_from(
        LipLoc::<B>::new(&wrong, &dev),
        &source,
        "encoder_camera.model.",
        "",
    );
    assert!(!report.is_complete());
    assert!(
        report.problems().contains("pos_embed"),
        "{}",
        report.problems()
    );
}
