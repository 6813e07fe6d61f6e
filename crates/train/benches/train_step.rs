//! One training step (forward both encoders, loss, backward, AdamW on the three groups)
//! for ViT-S and ResNet-50 @224 batch 8 and the small configs, the median of several
//! steps, in s/step and pairs/s, with the step's FLOPs as the fused kernels count them;
//! inference of both encoders as liploc-embed runs it (frames/s); the data loader alone;
//! and the machine's sgemm peak. `cargo bench -p liploc-train` (ViT-S takes a while on 2
//! cores; LIPLOC_BENCH_QUICK=1 skips it; LIPLOC_BENCH_ONLY=arch,.. times only those, as
//! `make bench-vs-torch` runs each config beside PyTorch's; LIPLOC_BENCH_STEPS=n, n steps
//! without the peak, for a profile). Built with `--features cuda` and run with
//! LIPLOC_BENCH_DEVICE=cuda, it times ViT-S @224 at batch 32 on the GPU in f32 and bf16
//! instead.

use burn::tensor::backend::AutodiffBackend;
use liploc_core::rng::Rng;
use liploc_model::transforms::InputConfig;
use liploc_model::{CpuTrainBackend, LipLoc, ModelConfig};
use liploc_train::data::Batch;
use liploc_train::{optimizers, step, Peer, TrainConfig};
use std::time::Instant;

/// Whether `arch` is timed: LIPLOC_BENCH_ONLY=a,b names the only ones.
fn selected(arch: &str) -> bool {
    std::env::var("LIPLOC_BENCH_ONLY")
        .ok()
        .is_none_or(|only| only.split(',').any(|a| a == arch))
}

/// The CPU step with the fused kernels (liploc_kernels), and, with
/// LIPLOC_BENCH_UNFUSED=1, also without them (burn's modules) in the same run.
fn bench(arch: &str, camera: [usize; 2], lidar: [usize; 2], batch: usize, steps: usize) {
    if !selected(arch) {
        return;
    }
    // The machine's speed drifts within minutes: the peak measured just before this
    // config's steps is the one its share of the peak is taken from (not when profiling).
    if std::env::var("LIPLOC_BENCH_STEPS").is_err() {
        let peak = sgemm_peak(threads(), 3);
        println!("peak  {arch:<24} camera {camera:?} lidar {lidar:?} batch {batch:>2}: {peak:.1} GFLOP/s");
    }
    let unfused = std::env::var("LIPLOC_BENCH_UNFUSED").is_ok();
    for fused in [true, false] {
        if !fused && !unfused {
            continue;
        }
        let run = || {
            let label = if fused { "cpu" } else { "burn" };
            bench_on::<CpuTrainBackend>(
                label,
                arch,
                camera,
                lidar,
                batch,
                steps,
                &Default::default(),
            )
        };
        if fused {
            run()
        } else {
            liploc_kernels::with_burn_modules(run)
        }
    }
}

fn bench_on<B: AutodiffBackend>(
    label: &str,
    arch: &str,
    camera: [usize; 2],
    lidar: [usize; 2],
    batch: usize,
    steps: usize,
    device: &B::Device,
) {
    let mut mc = ModelConfig::new(arch).expect("known arch");
    mc.camera_input = camera;
    mc.lidar_input = lidar;
    let cfg = TrainConfig::new(mc.clone(), InputConfig::liploc());
    let mut model = LipLoc::<B>::new(&mc, device);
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
        positives: None,
    };
    let lrs = [cfg.lr_camera, cfg.lr_lidar, cfg.lr_head];
    // LIPLOC_BENCH_STEPS=n: more steps (a profile of one architecture).
    let steps = std::env::var("LIPLOC_BENCH_STEPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(steps);
    // Warm-up, then the median step: this machine's other load comes and goes. The
    // warm-up's products are the step's FLOPs as the fused kernels count them (none on
    // other backends).
    let before = liploc_kernels::product_flops();
    (model, _) = step(model, &mut opt, &mc, &b, lrs, device, &Peer::solo()).expect("one device");
    let flops = liploc_kernels::product_flops() - before;
    if flops > 0 {
        println!("counted {arch:<24} camera {camera:?} lidar {lidar:?} batch {batch:>2}: {:.2} GFLOP/step", flops as f64 / 1e9);
    }
    // A ViT's last block leaves out work timm's does (both encoders are the same arch).
    if let liploc_model::config::Backbone::Vit(v) = &mc.backbone {
        let per_image = liploc_model::vit::class_token_savings(v, camera)
            + liploc_model::vit::class_token_savings(v, lidar);
        let skipped = (batch as u64 * per_image) as f64 / 1e9;
        println!("skipped {arch:<24} camera {camera:?} lidar {lidar:?} batch {batch:>2}: {skipped:.2} GFLOP/step");
    }
    let mut times = Vec::with_capacity(steps);
    for _ in 0..steps {
        let t = Instant::now();
        (model, _) =
            step(model, &mut opt, &mc, &b, lrs, device, &Peer::solo()).expect("one device");
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let per = times[steps / 2];
    println!("{label:<5} {arch:<24} camera {camera:?} lidar {lidar:?} batch {batch:>2}: {per:>7.3} s/step, {:>7.1} pairs/s", batch as f64 / per);
}

/// Inference as liploc-embed runs it: both encoders and heads on the CPU inference backend
/// (the fused forwards, BatchNorm on its running statistics), normalised embeddings, the
/// median of `reps` batches; a frame is one image and one scan, both embedded.
fn inference(arch: &str, camera: [usize; 2], lidar: [usize; 2], batch: usize, reps: usize) {
    use liploc_model::CpuBackend;
    if !selected(arch) {
        return;
    }
    let device = Default::default();
    let mut mc = ModelConfig::new(arch).expect("known arch");
    mc.camera_input = camera;
    mc.lidar_input = lidar;
    let model = LipLoc::<CpuBackend>::new(&mc, &device);
    let mut rng = Rng::new(2);
    let mut input = |s: [usize; 2]| {
        let values: Vec<f32> = (0..batch * 3 * s[0] * s[1])
            .map(|_| rng.normal() as f32)
            .collect();
        burn::tensor::Tensor::<CpuBackend, 1>::from_floats(values.as_slice(), &device)
            .reshape([batch, 3, s[0], s[1]])
    };
    let (xc, xl) = (input(camera), input(lidar));
    let run = || {
        let c = model.embed_camera(xc.clone(), true);
        let l = model.embed_lidar(xl.clone(), true);
        std::hint::black_box((c.into_data(), l.into_data()));
    };
    run();
    let mut times: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            run();
            t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    let per = times[reps / 2];
    println!("infer {arch:<24} camera {camera:?} lidar {lidar:?} batch {batch:>2}: {per:>7.3} s/batch, {:>7.1} frames/s", batch as f64 / per);
}

/// The data loader alone on a real frames file: batches of 32 with the liploc recipe's
/// augmentation, delivered through the prefetch queue.
fn loader(path: &str) {
    use liploc_train::data::{epoch_batches, prefetch, BatchSpec, FrameSet, Shard};
    let set = std::sync::Arc::new(FrameSet::open(&[path.into()], 4096).expect("frames file"));
    let batches = epoch_batches(set.len(), 32, 0, 0);
    let n: usize = batches.iter().map(|b| b.len()).sum();
    for workers in [1, 2] {
        let spec = BatchSpec {
            camera_size: [64, 160],
            lidar_size: [32, 160],
            input: InputConfig::liploc(),
            augment: true,
            negatives: false,
            positive_radius_m: None,
            cross_drive_share: 0.0,
            seed: 0,
            epoch: 0,
        };
        let t = Instant::now();
        for b in prefetch(set.clone(), batches.clone(), spec, workers, 4, Shard::WHOLE) {
            std::hint::black_box(b.expect("batch"));
        }
        println!(
            "data loader, {workers} worker(s), 64x160 + 32x160 with augmentation: {:.1} pairs/s",
            n as f64 / t.elapsed().as_secs_f64()
        );
    }
}

#[cfg(feature = "cuda")]
fn gpu() {
    use burn::backend::{cuda::CudaDevice, Autodiff, Cuda};
    let device = CudaDevice::new(0);
    let vit_s = ("vit_small_patch16_224", [224, 224], [224, 224], 32, 10);
    let (arch, camera, lidar, batch, steps) = vit_s;
    bench_on::<Autodiff<Cuda<f32>>>("f32", arch, camera, lidar, batch, steps, &device);
    bench_on::<Autodiff<Cuda<burn::tensor::bf16>>>(
        "bf16", arch, camera, lidar, batch, steps, &device,
    );
}

fn threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// The machine's limit for the step's products: a large square sgemm by the fused
/// kernels' path for it (`fused::panels` on several threads, gemm on one) on `threads`
/// threads, GFLOP/s of the best of
/// `reps`.
fn sgemm_peak(threads: usize, reps: usize) -> f64 {
    const N: usize = 2048;
    let mut rng = Rng::new(3);
    let a: Vec<f32> = (0..N * N).map(|_| rng.normal() as f32).collect();
    let b: Vec<f32> = (0..N * N).map(|_| rng.normal() as f32).collect();
    let mut c = vec![0f32; N * N];
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = Instant::now();
        liploc_kernels::sgemm(N, N, N, &a, &b, &mut c, threads);
        best = best.min(t.elapsed().as_secs_f64());
    }
    assert!(c[N + 1].is_finite());
    2.0 * (N * N * N) as f64 / best / 1e9
}

fn main() {
    // The allocator policy the stage binaries run under.
    liploc_cli::keep_freed_memory();
    liploc_kernels::setup();
    if std::env::var("LIPLOC_BENCH_DEVICE").as_deref() == Ok("cuda") {
        #[cfg(feature = "cuda")]
        return gpu();
        #[cfg(not(feature = "cuda"))]
        panic!("LIPLOC_BENCH_DEVICE=cuda needs a build with --features cuda");
    }
    if let Ok(path) = std::env::var("LIPLOC_BENCH_FRAMES") {
        loader(&path);
    }
    let threads = threads();
    println!("threads: {threads}");
    println!("cpu: {}", liploc_cli::cpu_name());
    // A run of some architectures (LIPLOC_BENCH_ONLY) has the peak beside each config.
    if std::env::var("LIPLOC_BENCH_ONLY").is_err() {
        println!(
            "sgemm peak: {:.1} GFLOP/s (the fused kernels' product, 2048^3 f32, {threads} threads, best of 5)",
            sgemm_peak(threads, 5)
        );
        println!("sgemm one thread: {:.1} GFLOP/s", sgemm_peak(1, 5));
    }
    let batch: usize = std::env::var("LIPLOC_BENCH_BATCH")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(16);
    bench("resnet_micro", [64, 160], [32, 160], batch, 7);
    bench("resnet_nano", [64, 160], [32, 160], batch, 9);
    bench("vit_micro", [64, 160], [32, 160], batch, 7);
    bench("vit_nano", [64, 160], [32, 160], batch, 9);
    // The demo's model at liploc-embed's default batch.
    inference("resnet_nano", [64, 160], [32, 160], 32, 7);
    if std::env::var("LIPLOC_BENCH_QUICK").is_err() {
        bench("vit_small_patch16_224", [224, 224], [224, 224], 8, 3);
        bench("resnet50", [224, 224], [224, 224], 8, 3);
        inference("vit_small_patch16_224", [224, 224], [224, 224], 16, 3);
    }
}
