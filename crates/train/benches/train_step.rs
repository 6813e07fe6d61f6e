//! One training step (forward both encoders, loss, backward, AdamW on the three groups)
//! for ViT-S @224 batch 8 and the small configs, in pairs/s; and the data loader alone.
//! `cargo bench -p liploc-train` (ViT-S takes a while on 2 cores; LIPLOC_BENCH_QUICK=1
//! skips it).

use liploc_core::rng::Rng;
use liploc_model::transforms::InputConfig;
use liploc_model::{CpuTrainBackend as B, LipLoc, ModelConfig};
use liploc_train::data::Batch;
use liploc_train::{optimizers, step, TrainConfig};
use std::time::Instant;

fn bench(arch: &str, camera: [usize; 2], lidar: [usize; 2], batch: usize, steps: usize) {
    let mut mc = ModelConfig::new(arch).expect("known arch");
    mc.camera_input = camera;
    mc.lidar_input = lidar;
    let cfg = TrainConfig::new(mc.clone(), InputConfig::liploc());
    let device = Default::default();
    let mut model = LipLoc::<B>::new(&mc, &device);
    let mut opt = optimizers::<B>(&cfg);
    let mut rng = Rng::new(1);
    let mut input = |s: [usize; 2]| {
        (0..batch * 3 * s[0] * s[1])
            .map(|_| rng.normal() as f32)
            .collect::<Vec<f32>>()
    };
    let b = Batch {
        n: batch,
        camera: input(camera),
        lidar: input(lidar),
        negative_camera: None,
        negative_lidar: None,
        positions: vec![None; batch],
    };
    let lrs = [cfg.lr_camera, cfg.lr_lidar, cfg.lr_head];
    (model, _) = step(model, &mut opt, &mc, &b, lrs, &device); // warm-up
    let t = Instant::now();
    for _ in 0..steps {
        (model, _) = step(model, &mut opt, &mc, &b, lrs, &device);
    }
    let per = t.elapsed().as_secs_f64() / steps as f64;
    println!("{arch:<24} camera {camera:?} lidar {lidar:?} batch {batch:>2}: {per:>7.3} s/step, {:>7.1} pairs/s", batch as f64 / per);
}

fn main() {
    println!(
        "threads: {}",
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    );
    let batch: usize = std::env::var("LIPLOC_BENCH_BATCH")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(16);
    bench("resnet_micro", [64, 160], [32, 160], batch, 3);
    bench("resnet_nano", [64, 160], [32, 160], batch, 3);
    bench("vit_micro", [64, 160], [32, 160], batch, 3);
    bench("vit_nano", [64, 160], [32, 160], batch, 3);
    if std::env::var("LIPLOC_BENCH_QUICK").is_err() {
        bench("vit_small_patch16_224", [224, 224], [224, 224], 8, 2);
    }
}
