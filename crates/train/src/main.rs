//! `liploc-train`: train the two encoders on frames MCAP files.

use anyhow::{bail, Context};
use clap::Parser;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use liploc_model::device::{check_cuda, parse_device, DeviceChoice};
use liploc_model::transforms::{CameraAugment, CoarseDropout, InputConfig, LidarAugment};
use liploc_model::{Backbone, LossKind, ModelConfig, Temperature};
use liploc_train::{train, EpochMetrics, InitWeights, Observer, TrainConfig, TrainData};
use std::io::IsTerminal;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-train",
    version,
    about = "Train the camera and LiDAR encoders of LIP-Loc on frames MCAP files",
    after_help = "Examples:\n  \
liploc-train --frames frames/kitti-03.mcap frames/kitti-04.mcap --out runs/exp_large\n  \
liploc-train --frames f.mcap --out runs/demo --model resnet_micro --camera-input 64x160 --lidar-input 32x160 --epochs 8\n  \
liploc-train --resume runs/exp_large           # continue after the last completed epoch\n\n\
--recipe liploc (default): InfoNCE, L2-normalised, learnable temperature, strong camera augmentation.\n\
--recipe release: the authors' soft targets, temperature 1, unnormalised, coarse dropout only."
)]
struct Args {
    /// Training frames files (liploc.frames MCAP).
    #[arg(long, num_args = 1..)]
    frames: Vec<PathBuf>,
    /// A JSON list of frames files (e.g. written from a data manifest).
    #[arg(long)]
    frames_list: Option<PathBuf>,
    /// Held-out validation frames (default: a random 20 % of the training frames, seed 42).
    #[arg(long, num_args = 1..)]
    val_frames: Vec<PathBuf>,
    /// Run directory to write.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue the run in this directory (its config.json gives every setting).
    #[arg(long)]
    resume: Option<PathBuf>,
    /// A training config JSON (as in a run's config.json "train"); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long, default_value = "vit_small_patch16_224")]
    model: String,
    /// liploc | release
    #[arg(long, default_value = "liploc")]
    recipe: String,
    /// infonce | soft-clip | triplet (overrides the recipe's)
    #[arg(long)]
    loss: Option<LossKind>,
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long)]
    batch: Option<usize>,
    /// Model input of the camera encoder, HxW.
    #[arg(long, value_parser = parse_hw)]
    camera_input: Option<[usize; 2]>,
    /// Model input of the LiDAR encoder, HxW.
    #[arg(long, value_parser = parse_hw)]
    lidar_input: Option<[usize; 2]>,
    #[arg(long)]
    lr_camera: Option<f64>,
    #[arg(long)]
    lr_lidar: Option<f64>,
    #[arg(long)]
    lr_head: Option<f64>,
    /// Fixed temperature instead of a learnable one.
    #[arg(long)]
    temperature: Option<f32>,
    /// Augmentation set: none | dropout (the release's coarse dropout) | strong (dropout + camera set).
    #[arg(long)]
    augment: Option<String>,
    /// LiDAR augmentation: azimuth roll (px), range jitter, point dropout, e.g. 8,0.01,0.05
    #[arg(long)]
    lidar_augment: Option<String>,
    /// Initial weights of the camera encoder (timm checkpoint, .safetensors or .pth).
    #[arg(long)]
    init_camera: Option<PathBuf>,
    #[arg(long)]
    init_lidar: Option<PathBuf>,
    /// A full model checkpoint under release key names (the release's best.pth, or .safetensors).
    #[arg(long)]
    init_release: Option<PathBuf>,
    #[arg(long)]
    seed: Option<u64>,
    /// Fraction of the training frames held out for validation (release: 0.2).
    #[arg(long)]
    val_fraction: Option<f64>,
    /// Stop each epoch after this many steps.
    #[arg(long)]
    max_steps: Option<usize>,
    /// Data loader threads.
    #[arg(long)]
    workers: Option<usize>,
    /// Decoded-frame cache in MiB.
    #[arg(long)]
    cache_mb: Option<usize>,
    /// cpu | cuda[:N]
    #[arg(long, default_value = "cpu")]
    device: String,
    #[arg(short, long)]
    quiet: bool,
}

fn parse_hw(s: &str) -> Result<[usize; 2], String> {
    let (h, w) = s.split_once('x').ok_or("expected HxW, e.g. 224x224")?;
    Ok([
        h.parse().map_err(|_| "bad height")?,
        w.parse().map_err(|_| "bad width")?,
    ])
}

struct Progress {
    bar: ProgressBar,
    quiet: bool,
    epochs: usize,
}

impl Observer for Progress {
    fn epoch_start(&mut self, epoch: usize, steps: usize) {
        self.bar.set_length(steps as u64);
        self.bar.set_position(0);
        self.bar
            .set_prefix(format!("epoch {}/{}", epoch + 1, self.epochs));
    }
    fn step(&mut self, loss: f64, pairs_per_s: f64) {
        self.bar
            .set_message(format!("loss {loss:.4}, {pairs_per_s:.1} pairs/s"));
        self.bar.inc(1);
    }
    fn epoch_end(&mut self, m: &EpochMetrics) {
        if !self.quiet {
            self.bar.suspend(|| {
                eprintln!(
                    "epoch {:>3}: train {:.4} val {:.4} | top-1 L->C {:.2} C->L {:.2} | cos cam {:.3} lidar {:.3} | scale {:.1}{} | lr {:.1e}/{:.1e}/{:.1e} | {:.1} pairs/s, {:.0} s",
                    m.epoch, m.train_loss, m.val_loss, m.top1_lidar_to_camera, m.top1_camera_to_lidar,
                    m.mean_cosine_camera, m.mean_cosine_lidar, m.logit_scale,
                    m.val_recall1_2d3d.map(|r| format!(" | val R@1 {r:.3}")).unwrap_or_default(),
                    m.lr_camera, m.lr_lidar, m.lr_head, m.pairs_per_s, m.seconds
                )
            });
        }
    }
    fn warn(&mut self, message: &str) {
        self.bar.suspend(|| eprintln!("warning: {message}"));
    }
}

fn build_config(a: &Args) -> anyhow::Result<TrainConfig> {
    let mut cfg: TrainConfig = match &a.config {
        Some(p) => {
            let v: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            )
            .with_context(|| format!("{} is not JSON", p.display()))?;
            serde_json::from_value(v.get("train").cloned().unwrap_or(v))
                .with_context(|| format!("{} is not a training config", p.display()))?
        }
        None => {
            if Backbone::by_name(&a.model).is_none() {
                bail!(
                    "unknown model '{}'; known: {}",
                    a.model,
                    Backbone::NAMES.join(", ")
                );
            }
            match a.recipe.as_str() {
                "liploc" => TrainConfig::new(
                    ModelConfig::new(&a.model).expect("checked"),
                    InputConfig::liploc(),
                ),
                "release" => TrainConfig::new(
                    ModelConfig::release(&a.model).expect("checked"),
                    InputConfig::release(),
                ),
                other => bail!("unknown recipe '{other}' (liploc, release)"),
            }
        }
    };
    if let Some(l) = a.loss {
        cfg.model.loss = l;
    }
    if let Some(t) = a.temperature {
        cfg.model.temperature = Temperature::Fixed { t };
    }
    macro_rules! set {
        ($field:expr, $value:expr) => {
            if let Some(v) = $value {
                $field = v;
            }
        };
    }
    set!(cfg.epochs, a.epochs);
    set!(cfg.batch_size, a.batch);
    set!(cfg.model.camera_input, a.camera_input);
    set!(cfg.model.lidar_input, a.lidar_input);
    set!(cfg.lr_camera, a.lr_camera);
    set!(cfg.lr_lidar, a.lr_lidar);
    set!(cfg.lr_head, a.lr_head);
    set!(cfg.seed, a.seed);
    set!(cfg.val_fraction, a.val_fraction);
    set!(cfg.workers, a.workers);
    set!(cfg.cache_mb, a.cache_mb);
    if a.max_steps.is_some() {
        cfg.max_steps_per_epoch = a.max_steps;
    }
    if let Some(s) = &a.lidar_augment {
        let v: Vec<&str> = s.split(',').collect();
        if v.len() != 3 {
            bail!("--lidar-augment wants roll_px,range_jitter,point_dropout");
        }
        cfg.input.lidar_augment = LidarAugment {
            roll_px: v[0].parse()?,
            range_jitter: v[1].parse()?,
            point_dropout: v[2].parse()?,
        };
    }
    if a.recipe == "release" && a.config.is_none() {
        cfg.input.camera_augment = CameraAugment::NONE;
    }
    match a.augment.as_deref() {
        None => {}
        Some("none") => {
            cfg.input.camera_augment = CameraAugment::NONE;
            cfg.input.coarse_dropout = CoarseDropout::NONE;
        }
        Some("dropout") => {
            cfg.input.camera_augment = CameraAugment::NONE;
            cfg.input.coarse_dropout = CoarseDropout::RELEASE;
        }
        Some("strong") => {
            cfg.input.camera_augment = CameraAugment::STRONG;
            cfg.input.coarse_dropout = CoarseDropout::RELEASE;
        }
        Some("camera") => {
            cfg.input.camera_augment = CameraAugment::STRONG;
            cfg.input.coarse_dropout = CoarseDropout::NONE;
        }
        Some(other) => bail!("unknown --augment '{other}' (none, dropout, strong, camera)"),
    }
    cfg.model.validate().map_err(anyhow::Error::msg)?;
    Ok(cfg)
}

fn run(a: Args) -> anyhow::Result<()> {
    // The device first: nothing is read or written for a device that is not there.
    let device = parse_device(&a.device).map_err(anyhow::Error::msg)?;
    if let DeviceChoice::Cuda(index) = device {
        check_cuda(index, "liploc-train").map_err(anyhow::Error::msg)?;
    }
    let (cfg, out, resume, data) = if let Some(dir) = &a.resume {
        let previous = liploc_train::CheckpointConfig::read(dir)?;
        let data = TrainData {
            train_files: previous.train_files.clone(),
            val_files: previous.val_files.clone(),
        };
        let mut cfg = previous.train.clone();
        if let Some(e) = a.epochs {
            cfg.epochs = e;
        }
        (cfg, dir.clone(), true, data)
    } else {
        let mut frames = a.frames.clone();
        if let Some(list) = &a.frames_list {
            let v: Vec<PathBuf> = serde_json::from_str(&std::fs::read_to_string(list)?)
                .with_context(|| format!("{} is not a JSON list of paths", list.display()))?;
            frames.extend(v);
        }
        if frames.is_empty() {
            bail!("no training frames: give --frames FILE.mcap ... or --resume RUN_DIR");
        }
        let out = a
            .out
            .clone()
            .context("--out RUN_DIR is required (or --resume RUN_DIR)")?;
        (
            build_config(&a)?,
            out,
            false,
            TrainData {
                train_files: frames,
                val_files: a.val_frames.clone(),
            },
        )
    };
    let init = InitWeights {
        camera: a.init_camera.clone(),
        lidar: a.init_lidar.clone(),
        full: a.init_release.clone(),
    };
    let bar = if a.quiet || !std::io::stderr().is_terminal() {
        ProgressBar::with_draw_target(None, ProgressDrawTarget::hidden())
    } else {
        ProgressBar::new(0)
    };
    bar.set_style(
        ProgressStyle::with_template("{prefix} {bar:30} {pos}/{len} {msg}")
            .expect("static template"),
    );
    let mut progress = Progress {
        bar,
        quiet: a.quiet,
        epochs: cfg.epochs,
    };
    if !a.quiet {
        eprintln!("liploc-train: {} ({:?} loss, normalised {}, {:?}), camera {:?} lidar {:?}, batch {}, {} epochs, lr {:.0e}/{:.0e}/{:.0e}",
            cfg.model.arch, cfg.model.loss, cfg.model.normalize, cfg.model.temperature, cfg.model.camera_input, cfg.model.lidar_input,
            cfg.batch_size, cfg.epochs, cfg.lr_camera, cfg.lr_lidar, cfg.lr_head);
    }
    let started = std::time::Instant::now();
    let history = match device {
        DeviceChoice::Cpu => train::<liploc_model::CpuTrainBackend>(
            &cfg,
            &data,
            &out,
            &init,
            resume,
            &Default::default(),
            &mut progress,
        )?,
        DeviceChoice::Cuda(index) => {
            run_cuda(index, &cfg, &data, &out, &init, resume, &mut progress)?
        }
    };
    progress.bar.finish_and_clear();
    if !a.quiet {
        let last = history.last();
        eprintln!(
            "wrote {}: {} epochs, last val loss {:.4}{}, {:.1} s",
            out.display(),
            history.len(),
            last.map(|m| m.val_loss).unwrap_or(f64::NAN),
            last.and_then(|m| m.val_recall1_2d3d)
                .map(|r| format!(", val R@1 {r:.3}"))
                .unwrap_or_default(),
            started.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

#[cfg(feature = "cuda")]
fn run_cuda(
    index: usize,
    cfg: &TrainConfig,
    data: &TrainData,
    out: &std::path::Path,
    init: &InitWeights,
    resume: bool,
    obs: &mut dyn Observer,
) -> anyhow::Result<Vec<EpochMetrics>> {
    let device = burn::backend::cuda::CudaDevice::new(index);
    Ok(train::<burn::backend::Autodiff<burn::backend::Cuda>>(
        cfg, data, out, init, resume, &device, obs,
    )?)
}

#[cfg(not(feature = "cuda"))]
fn run_cuda(
    _: usize,
    _: &TrainConfig,
    _: &TrainData,
    _: &std::path::Path,
    _: &InitWeights,
    _: bool,
    _: &mut dyn Observer,
) -> anyhow::Result<Vec<EpochMetrics>> {
    unreachable!("check_cuda refuses CUDA in a build without it")
}

fn main() {
    let a = Args::parse();
    if let Err(e) = run(a) {
        eprintln!("liploc-train: error: {e:#}");
        std::process::exit(1);
    }
}
