//! Embedding throughput (frames/s, eval mode, one modality): ViT-S @224 and the demo
//! config, on random inputs (the encoder's cost does not depend on the pixels), next to
//! the input transform alone. `cargo bench -p liploc-embed`.

use burn::tensor::{Tensor, TensorData};
use liploc_core::frames::RgbImage;
use liploc_model::transforms::{camera_input, InputConfig};
use liploc_model::{CpuBackend as B, LipLoc, ModelConfig};
use std::time::Instant;

fn bench(arch: &str, input: [usize; 2], batch: usize, reps: usize) {
    let mut m = ModelConfig::new(arch).expect("known arch");
    m.camera_input = input;
    let device = Default::default();
    let model = LipLoc::<B>::new(&m, &device);
    let x = || {
        Tensor::<B, 4>::from_data(
            TensorData::new(
                vec![0.1f32; batch * 3 * input[0] * input[1]],
                [batch, 3, input[0], input[1]],
            ),
            &device,
        )
    };
    std::hint::black_box(model.embed_camera(x(), true).into_data()); // warm-up
    let t = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(model.embed_camera(x(), true).into_data());
    }
    let fps = (batch * reps) as f64 / t.elapsed().as_secs_f64();
    let img = RgbImage {
        width: 224,
        height: 224,
        data: vec![90; 224 * 224 * 3],
    };
    let t = Instant::now();
    for _ in 0..batch * reps {
        std::hint::black_box(camera_input(&img, input, &InputConfig::liploc(), None));
    }
    let tf = (batch * reps) as f64 / t.elapsed().as_secs_f64();
    println!("{arch:<24} input {input:?}: {fps:>8.1} frames/s embedded (transform alone {tf:.0} frames/s)");
}

fn main() {
    // The kernels' setup, as the stage binaries make it.
    liploc_kernels::setup();
    bench("resnet_nano", [64, 160], 32, 5);
    bench("vit_small_patch16_224", [224, 224], 8, 2);
}
