//! Data-parallel training on CPU workers: one replica against two (threads of one
//! process, burn's collective all-reduce between them) at the same whole batch, on a
//! test-made frames file: median s/step (fastest of three alternating rounds) and pairs/s
//! of each, and how far the two runs'
//! per-step losses lie apart from the same initial weights (LayerNorm ViT: rounding;
//! BatchNorm ResNet: each replica normalises over its own half of the batch); and the
//! gradients' all-reduce one parameter at a time against all at once.
//! `cargo bench -p liploc-train --bench replicas`.

use burn::tensor::backend::Backend;
use liploc_model::{CpuTrainBackend as B, LipLoc, ModelConfig};
use liploc_train::{train_parallel, InitWeights, Layout, Observer, Start, TrainConfig, TrainData};
use std::path::Path;
use std::time::Instant;

/// Each step's loss and the time it ended.
struct Steps(Vec<(f64, Instant)>);

impl Observer for Steps {
    fn step(&mut self, loss: f64, _pairs_per_s: f64) {
        self.0.push((loss, Instant::now()));
    }
}

fn config(
    arch: &str,
    camera: [usize; 2],
    lidar: [usize; 2],
    batch: usize,
    steps: usize,
) -> TrainConfig {
    let mut m = ModelConfig::new(arch).expect("known arch");
    (m.camera_input, m.lidar_input, m.dropout) = (camera, lidar, 0.0);
    let mut c = TrainConfig::new(m, liploc_model::transforms::InputConfig::release());
    (c.batch_size, c.epochs, c.max_steps_per_epoch, c.workers) = (batch, 1, Some(steps), 2);
    c
}

/// Median seconds per step (the first two left out: warm-up) and the per-step losses.
fn run(
    cfg: &TrainConfig,
    files: &[std::path::PathBuf],
    init: &InitWeights,
    dir: &Path,
    replicas: usize,
) -> (f64, Vec<f64>) {
    let out = dir.join(format!("run-{replicas}"));
    let _ = std::fs::remove_dir_all(&out);
    let data = TrainData {
        train_files: files.to_vec(),
        val_files: vec![],
    };
    let layout = Layout {
        local: replicas,
        nodes: None,
    };
    let devices = vec![Default::default(); replicas];
    let mut steps = Steps(vec![]);
    let started = Instant::now();
    train_parallel::<B>(
        cfg,
        &data,
        &out,
        init,
        Start::New,
        &devices,
        &layout,
        &mut steps,
    )
    .expect("training");
    let mut times: Vec<f64> = steps
        .0
        .iter()
        .scan(started, |last, (_, t)| {
            let dt = t.duration_since(*last).as_secs_f64();
            *last = *t;
            Some(dt)
        })
        .skip(2)
        .collect();
    times.sort_by(f64::total_cmp);
    (
        times[times.len() / 2],
        steps.0.iter().map(|s| s.0).collect(),
    )
}

/// Two CPU replicas summing vit_micro's gradients (its parameters' shapes): one
/// all-reduce per parameter against one of them all laid end to end (what
/// `Peer::sum_gradients` does), median ms of 20 rounds each.
fn gradient_all_reduce() {
    use burn::collective::{self, CollectiveConfig, PeerId, ReduceOperation};
    use burn::tensor::{Tensor, TensorPrimitive};
    type Inner = liploc_model::CpuBackend;
    let cfg = config("vit_micro", [64, 160], [32, 160], 16, 1);
    let device = Default::default();
    let (named, _) = liploc_model::weights::named_tensors::<Inner, _>(&LipLoc::<Inner>::new(
        &cfg.model, &device,
    ));
    let lengths: Vec<usize> = named.values().map(|t| t.data.len()).collect();
    let total: usize = lengths.iter().sum();
    let timed = |k: u32, lengths: Vec<usize>| {
        std::thread::spawn(move || {
            let id = PeerId::from(k);
            let config = CollectiveConfig::default().with_num_devices(2);
            collective::register::<Inner>(id, Default::default(), config).expect("register");
            let (mut each, mut once) = (vec![], vec![]);
            for _ in 0..20 {
                let parts: Vec<Tensor<Inner, 1>> = lengths
                    .iter()
                    .map(|&n| Tensor::ones([n], &Default::default()))
                    .collect();
                let t = Instant::now();
                for p in parts.clone() {
                    collective::all_reduce::<Inner>(
                        id,
                        p.into_primitive().tensor(),
                        ReduceOperation::Sum,
                    )
                    .expect("all-reduce");
                }
                each.push(t.elapsed().as_secs_f64());
                let t = Instant::now();
                let flat = Tensor::cat(parts, 0);
                let summed = collective::all_reduce::<Inner>(
                    id,
                    flat.into_primitive().tensor(),
                    ReduceOperation::Sum,
                )
                .expect("all-reduce");
                let summed = Tensor::<Inner, 1>::from_primitive(TensorPrimitive::Float(summed));
                let mut at = 0;
                for &n in &lengths {
                    let _ = summed.clone().slice(at..at + n);
                    at += n;
                }
                once.push(t.elapsed().as_secs_f64());
            }
            collective::finish_collective::<Inner>(id).expect("finish");
            let median = |mut v: Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v[v.len() / 2] * 1e3
            };
            (median(each), median(once))
        })
    };
    let (a, b) = (timed(0, lengths.clone()), timed(1, lengths.clone()));
    let ((each, once), _) = (a.join().expect("replica 0"), b.join().expect("replica 1"));
    println!(
        "gradient all-reduce, vit_micro ({} tensors, {:.1} M values), 2 CPU replicas: one per parameter {each:.2} ms, all in one {once:.2} ms",
        lengths.len(),
        total as f64 / 1e6
    );
}

fn main() {
    liploc_cli::keep_freed_memory();
    liploc_kernels::setup();
    let dir = tempfile::tempdir().expect("temp dir");
    let frames = dir.path().join("f.mcap");
    liploc_testkit::frames_file(&frames, 96, 3, true);
    let files = vec![frames];
    println!(
        "data-parallel CPU workers on {} ({} threads): the whole batch on 1 replica vs 2",
        liploc_cli::cpu_name(),
        rayon::current_num_threads()
    );
    println!("| config | batch | 1 replica s/step | 2 replicas s/step | speed-up | pairs/s 1 / 2 | loss apart (max rel.) |");
    println!("| --- | ---: | ---: | ---: | ---: | ---: | ---: |");
    gradient_all_reduce();
    for (arch, camera, lidar, batch, steps) in [
        ("vit_nano", [64, 160], [32, 160], 16, 40),
        ("resnet_nano", [64, 160], [32, 160], 16, 40),
        ("vit_micro", [64, 160], [32, 160], 16, 16),
    ] {
        let cfg = config(arch, camera, lidar, batch, steps);
        // The same initial weights for both (a data-parallel run draws them in another order).
        let device = Default::default();
        B::seed(&device, 7);
        let model = LipLoc::<B>::new(&cfg.model, &device);
        let weights = dir.path().join(format!("{arch}.safetensors"));
        std::fs::write(&weights, liploc_checkpoint::model_bytes(&model, &cfg.model))
            .expect("write");
        let init = InitWeights {
            full: Some(weights),
            ..Default::default()
        };
        // Three alternating rounds, the fastest median of each side (the machine is shared).
        let (mut one, mut two) = (f64::INFINITY, f64::INFINITY);
        let (mut l1, mut l2) = (vec![], vec![]);
        for _ in 0..3 {
            let (t, l) = run(&cfg, &files, &init, dir.path(), 1);
            (one, l1) = (one.min(t), l);
            let (t, l) = run(&cfg, &files, &init, dir.path(), 2);
            (two, l2) = (two.min(t), l);
        }
        let apart = l1
            .iter()
            .zip(&l2)
            .map(|(a, b)| (a - b).abs() / a.abs())
            .fold(0.0, f64::max);
        println!(
            "| {arch} {}x{} | {batch} | {one:.3} | {two:.3} | {:.2}x | {:.1} / {:.1} | {apart:.1e} |",
            camera[1],
            camera[0],
            one / two,
            batch as f64 / one,
            batch as f64 / two
        );
    }
}
