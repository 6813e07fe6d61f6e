//! `liploc-train`'s flags and how they become a training config: the recipe's defaults,
//! then each flag over them; with `--resume`, the run's own config (only `--epochs` may
//! change).

use anyhow::Context;
use clap::builder::PossibleValuesParser;
use clap::Parser;

use liploc_checkpoint::{CheckpointConfig, CrossDrive, LrSchedule};
use liploc_cli::{one_of, usage, Device, ImageSize, QuietArg};
use liploc_model::transforms::{
    CameraAugment, CameraNormalise, CoarseDropout, InputConfig, LidarAugment,
};
use liploc_model::{Backbone, LossKind, ModelConfig, Pooling, RangePrediction, Temperature};
use liploc_train::{InitWeights, Start, TrainConfig, TrainData};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-train",
    version,
    about = "Train the camera and LiDAR encoders of LIP-Loc on frames MCAP files",
    after_help = "Examples:\n  \
liploc-train --frames frames/kitti-03.mcap frames/kitti-04.mcap --out runs/exp_large\n  \
liploc-train --frames f.mcap --out runs/demo --model resnet_micro --camera-input-size 160x64 --lidar-input-size 160x32 --epochs 8\n  \
liploc-train --resume runs/exp_large           # continue after the last completed epoch\n\n\
--recipe liploc (default): InfoNCE, L2-normalised, learnable temperature, strong camera augmentation.\n\
--recipe release: the authors' soft targets, temperature 1, unnormalised, coarse dropout only.\n\
--recipe unseen: liploc's loss and model for places never trained on: no camera augmentation, weights\n  \
averaged from epoch E - E/4 on, and with --shared-world a quarter of the pairs across drives of one place.\n\
Image sizes are WxH on every flag of every liploc stage."
)]
pub struct Args {
    /// Training frames files (liploc.frames MCAP).
    #[arg(long, num_args = 1.., value_name = "FILE")]
    frames: Vec<PathBuf>,
    /// A JSON list of frames files (e.g. written from a data manifest), added to --frames.
    #[arg(long, value_name = "FILE")]
    frames_list: Option<PathBuf>,
    /// Held-out validation frames (default: a random 20 % of the training frames, seed 42).
    #[arg(long, num_args = 1.., value_name = "FILE")]
    val_frames: Vec<PathBuf>,
    /// Run directory to write (liploc.checkpoint/1).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Continue the run in this directory (its config.json gives every setting; only
    /// --epochs may differ, and its frames files must be unchanged).
    #[arg(long, value_name = "DIR")]
    resume: Option<PathBuf>,
    /// Start over in --out even if it holds an earlier run (its files are removed).
    #[arg(long, conflicts_with = "resume")]
    force: bool,
    /// A training config JSON (as in a run's config.json "train"); flags override it.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Encoder architecture of both modalities [default: vit_small_patch16_224].
    #[arg(long, value_parser = PossibleValuesParser::new(Backbone::NAMES))]
    model: Option<String>,
    /// Loss, normalisation, temperature and augmentation defaults [default: liploc].
    #[arg(long, value_parser = one_of::<Recipe>())]
    recipe: Option<Recipe>,
    /// Loss (overrides the recipe's).
    #[arg(long, value_parser = one_of::<LossKind>())]
    loss: Option<LossKind>,
    /// Epochs to train (with --resume: the new total).
    #[arg(long)]
    epochs: Option<usize>,
    /// Pairs per batch (the contrastive loss compares all N x N pairs).
    #[arg(long)]
    batch: Option<usize>,
    /// Model input of the camera encoder, WxH.
    #[arg(long, value_name = "WxH")]
    camera_input_size: Option<ImageSize>,
    /// Model input of the LiDAR encoder, WxH.
    #[arg(long, value_name = "WxH")]
    lidar_input_size: Option<ImageSize>,
    /// Deprecated: --camera-input-size WxH (this old flag reads HxW).
    #[arg(long, hide = true, value_parser = ImageSize::parse_height_first, conflicts_with = "camera_input_size")]
    camera_input: Option<ImageSize>,
    /// Deprecated: --lidar-input-size WxH (this old flag reads HxW).
    #[arg(long, hide = true, value_parser = ImageSize::parse_height_first, conflicts_with = "lidar_input_size")]
    lidar_input: Option<ImageSize>,
    /// Learning rate of the camera encoder (release: 1e-5).
    #[arg(long)]
    lr_camera: Option<f64>,
    /// Learning rate of the LiDAR encoder (release: 1e-4).
    #[arg(long)]
    lr_lidar: Option<f64>,
    /// Learning rate of the projection heads (release: 1e-3).
    #[arg(long)]
    lr_head: Option<f64>,
    /// Learning-rate schedule: plateau (the release's ReduceLROnPlateau on the validation
    /// loss) or cosine (half a cosine from the rates given to 0 over --epochs, per epoch).
    #[arg(long, value_parser = one_of::<LrSchedule>())]
    lr_schedule: Option<LrSchedule>,
    /// AdamW weight decay of the two encoders, e.g. 0.05 (release: none; the heads keep
    /// the release's 1e-3).
    #[arg(long, value_name = "W")]
    weight_decay: Option<f64>,
    /// Dropout in the projection heads' second layer (the release: 0.1).
    #[arg(long, value_name = "P", value_parser = probability)]
    head_dropout: Option<f32>,
    /// Fixed temperature (> 0) instead of a learnable one.
    #[arg(long, value_parser = positive)]
    temperature: Option<f32>,
    /// Augmentation set (overrides the recipe's).
    #[arg(long, value_parser = one_of::<Augment>())]
    augment: Option<Augment>,
    /// Camera augmentation: brightness/contrast/saturation jitter, hue shift (turns, up to
    /// 0.5), gamma (>= 1), greyscale probability, affine scale and shift; replaces the
    /// --augment set's camera part [strong: 0.5,0.05,1.5,0.2,0.08,0.06].
    #[arg(long, value_name = "JITTER,HUE,GAMMA,GREY,SCALE,SHIFT")]
    camera_augment: Option<String>,
    /// LiDAR augmentation: azimuth roll (px), range jitter, point dropout, e.g. 8,0.01,0.05
    #[arg(long, value_name = "ROLL,JITTER,DROPOUT")]
    lidar_augment: Option<String>,
    /// Mirror this fraction of training pairs left to right, camera and range image
    /// together (a mirrored place; the range crop is centred on the camera's axis).
    #[arg(long, value_name = "P", value_parser = probability)]
    mirror: Option<f32>,
    /// Give this fraction of training camera images a cast shadow: a band of the image
    /// below a slanted edge darkened to 35-75 % (low sun, buildings, trees).
    #[arg(long, value_name = "P", value_parser = probability)]
    camera_shadows: Option<f32>,
    /// Normalisation of camera values for the encoder: imagenet (ImageNet's mean and
    /// std, the release's) or per-image (each image's own per channel: the same input
    /// under a brighter or dimmer, warmer or colder light) [default: imagenet].
    #[arg(long, value_parser = one_of::<CameraNormalise>())]
    camera_normalise: Option<CameraNormalise>,
    /// Pooling of ResNet features: average (timm, the release), gem (generalised mean,
    /// exponent --gem-p) or netvlad (--vlad-clusters learned clusters; a head the
    /// release's class cannot load) [default: average].
    #[arg(long, value_parser = one_of::<PoolingArg>())]
    pooling: Option<PoolingArg>,
    /// Weight averaging: from the end of epoch N (1-based) on, model.safetensors is the
    /// mean of the weights after each epoch since, e.g. --epochs 20 --average-from 15.
    #[arg(long, value_name = "N")]
    average_from: Option<usize>,
    /// Weight of the range prediction objective: the camera encoder's feature also predicts
    /// the LiDAR input averaged over 8 x 8-pixel cells (mean squared error), e.g. 1.
    #[arg(long, value_name = "WEIGHT", value_parser = positive)]
    range_prediction: Option<f32>,
    /// GeM's exponent (>= 1) with --pooling gem.
    #[arg(long, default_value_t = 3.0, requires = "pooling")]
    gem_p: f32,
    /// NetVLAD's number of clusters with --pooling netvlad.
    #[arg(long, default_value_t = 8, requires = "pooling")]
    vlad_clusters: usize,
    /// Multi-positive InfoNCE: frames of one frames file within this many metres of each
    /// other in a batch are positives of each other rather than negatives (near duplicates
    /// of one place); needs poses and the infonce loss.
    #[arg(long, value_name = "METRES")]
    positive_radius: Option<f64>,
    /// Batch composition: each batch holds batch/K frames of each of K frames files (hard
    /// negatives from other places of one drive) [default: a random draw over all files].
    #[arg(long, value_name = "K")]
    batch_drives: Option<usize>,
    /// Cross-drive pairs: this share of training pairs takes its LiDAR scan from another
    /// drive of the same place (another lane, other parked cars: a map made on another
    /// day), a frame within 3 m heading the same way; needs --shared-world.
    #[arg(long, value_name = "P", value_parser = probability, requires = "shared_world")]
    cross_drive: Option<f32>,
    /// Sequences whose poses share one world frame, the drives of one town, named as
    /// liploc-preprocess --sequence takes them (10 or 2013_05_28_drive_0010_sync), e.g.
    /// --shared-world 10,20 --shared-world 11,21; repeat per town.
    /// Needs --cross-drive or --recipe unseen.
    #[arg(long, value_name = "SEQ,SEQ,...")]
    shared_world: Vec<String>,
    /// Initial weights of the camera encoder (timm checkpoint, .safetensors or .pth).
    #[arg(long, value_name = "FILE")]
    init_camera: Option<PathBuf>,
    /// Initial weights of the LiDAR encoder (timm checkpoint, .safetensors or .pth).
    #[arg(long, value_name = "FILE")]
    init_lidar: Option<PathBuf>,
    /// A full model checkpoint under release key names (the release's best.pth, or .safetensors).
    #[arg(long, value_name = "FILE")]
    init_release: Option<PathBuf>,
    /// Seed of initialisation, shuffling and augmentation.
    #[arg(long)]
    seed: Option<u64>,
    /// Fraction of the training frames held out for validation, in (0, 1) (release: 0.2).
    #[arg(long, value_parser = fraction)]
    val_fraction: Option<f64>,
    /// Stop each epoch after this many steps (smoke runs).
    #[arg(long)]
    max_steps: Option<usize>,
    /// Data loader threads.
    #[arg(long)]
    workers: Option<usize>,
    /// Decoded-frame cache in MiB.
    #[arg(long)]
    cache_mb: Option<usize>,
    /// Where the model runs: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu", value_name = "DEVICE")]
    pub device: Device,
    #[command(flatten)]
    pub replicas: ReplicaArgs,
    #[command(flatten)]
    pub quiet: QuietArg,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Recipe {
    Liploc,
    Release,
    Unseen,
}

liploc_core::named!(
    Recipe,
    "recipe",
    Liploc => "liploc": "InfoNCE, L2-normalised embeddings, learnable temperature, strong camera augmentation",
    Release => "release": "the authors' soft targets, temperature 1, unnormalised, coarse dropout only",
    Unseen => "unseen": "liploc's for places never trained on: no camera augmentation, weights averaged over the last quarter of the epochs, a quarter of the pairs across drives of one place (with --shared-world)",
);

/// `--pooling`: the kinds of [`Pooling`], whose parameters come from their own flags.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PoolingArg {
    Average,
    Gem,
    Netvlad,
}

liploc_core::named!(
    PoolingArg,
    "pooling",
    Average => "average": "global average pool",
    Gem => "gem": "generalised mean (GeM) with exponent --gem-p",
    Netvlad => "netvlad": "NetVLAD with --vlad-clusters clusters",
);

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Augment {
    None,
    Dropout,
    Strong,
    Camera,
}

liploc_core::named!(
    Augment,
    "augmentation set",
    None => "none": "no augmentation",
    Dropout => "dropout": "the release's coarse dropout on both modalities",
    Strong => "strong": "coarse dropout and the strong camera set",
    Camera => "camera": "the strong camera set only",
);

fn parse_camera_augment(s: &str) -> Option<CameraAugment> {
    let v: Vec<f32> = s
        .split(',')
        .map(|x| x.trim().parse().ok())
        .collect::<Option<_>>()?;
    let [jitter, hue, gamma, greyscale_p, scale, shift] = v[..] else {
        return None;
    };
    let a = CameraAugment {
        jitter,
        hue,
        gamma,
        greyscale_p,
        scale,
        shift,
    };
    let in_range = v.iter().all(|x| x.is_finite() && *x >= 0.0)
        && gamma >= 1.0
        && greyscale_p <= 1.0
        && hue <= 0.5;
    in_range.then_some(a)
}

fn parse_lidar_augment(s: &str) -> Option<LidarAugment> {
    let v: Vec<&str> = s.split(',').collect();
    let [roll, jitter, dropout] = v[..] else {
        return None;
    };
    Some(LidarAugment {
        roll_px: roll.trim().parse().ok()?,
        range_jitter: jitter.trim().parse().ok()?,
        point_dropout: dropout.trim().parse().ok()?,
    })
}

fn positive(s: &str) -> Result<f32, String> {
    let v: f32 = s.parse().map_err(|_| format!("'{s}' is not a number"))?;
    if v > 0.0 && v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{v} must be positive"))
    }
}

fn probability(s: &str) -> Result<f32, String> {
    let v: f32 = s.parse().map_err(|_| format!("'{s}' is not a number"))?;
    if (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} is not a probability in [0, 1]"))
    }
}

fn fraction(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("'{s}' is not a number"))?;
    if v > 0.0 && v < 1.0 {
        Ok(v)
    } else {
        Err(format!("{v} is not between 0 and 1 (exclusive)"))
    }
}

/// What a `liploc-train` command asks for: the run's settings, where it goes, and how it
/// starts.
pub struct Request {
    pub cfg: TrainConfig,
    pub out: PathBuf,
    pub start: Start,
    pub data: TrainData,
    pub init: InitWeights,
}

/// The request of these flags (reads a --config, --frames-list or the resumed run's config).
pub fn request(a: &Args) -> anyhow::Result<Request> {
    if a.camera_input.is_some() || a.lidar_input.is_some() {
        eprintln!("liploc-train: warning: --camera-input / --lidar-input (HxW) are deprecated; use --camera-input-size / --lidar-input-size (WxH)");
    }
    let (cfg, out, start, data) = if let Some(dir) = &a.resume {
        let (cfg, data) = resume_config(a, dir)?;
        (cfg, dir.clone(), Start::Resume, data)
    } else {
        let mut frames = a.frames.clone();
        if let Some(list) = &a.frames_list {
            let text = std::fs::read_to_string(list)
                .with_context(|| format!("reading {}", list.display()))?;
            let v: Vec<PathBuf> = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a JSON list of paths", list.display()))?;
            frames.extend(v);
        }
        if frames.is_empty() {
            return Err(usage(
                "no training frames: give --frames FILE.mcap ... or --resume RUN_DIR",
            ));
        }
        let out = a
            .out
            .clone()
            .ok_or_else(|| usage("--out RUN_DIR is required (or --resume RUN_DIR)"))?;
        // A missing file is named with its flag before anything starts.
        for (flag, files) in [("--frames", &frames), ("--val-frames", &a.val_frames)] {
            for f in files {
                std::fs::metadata(f)
                    .map_err(|e| liploc_core::Error::io(f, e))
                    .context(flag)?;
            }
        }
        let data = TrainData {
            train_files: frames,
            val_files: a.val_frames.clone(),
        };
        let start = if a.force { Start::Replace } else { Start::New };
        (build_config(a)?, out, start, data)
    };
    let init = InitWeights {
        camera: a.init_camera.clone(),
        lidar: a.init_lidar.clone(),
        full: a.init_release.clone(),
    };
    Ok(Request {
        cfg,
        out,
        start,
        data,
        init,
    })
}

fn base_config(a: &Args) -> anyhow::Result<TrainConfig> {
    Ok(match &a.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            let v: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("{} is not JSON", p.display()))?;
            serde_json::from_value(v.get("train").cloned().unwrap_or(v))
                .with_context(|| format!("{} is not a training config", p.display()))?
        }
        None => match a.recipe.unwrap_or(Recipe::Liploc) {
            Recipe::Liploc => TrainConfig::new(
                ModelConfig::new(model_name(a)).ok_or_else(|| usage("unknown model"))?,
                InputConfig::liploc(),
            ),
            Recipe::Release => {
                let mut c = TrainConfig::new(
                    ModelConfig::release(model_name(a)).ok_or_else(|| usage("unknown model"))?,
                    InputConfig::release(),
                );
                c.input.camera_augment = CameraAugment::NONE;
                c
            }
            Recipe::Unseen => {
                let mut c = TrainConfig::new(
                    ModelConfig::new(model_name(a)).ok_or_else(|| usage("unknown model"))?,
                    InputConfig::liploc(),
                );
                (c.input.camera_augment, c.input.coarse_dropout) =
                    (CameraAugment::NONE, CoarseDropout::NONE);
                c
            }
        },
    })
}

fn model_name(a: &Args) -> &str {
    a.model.as_deref().unwrap_or("vit_small_patch16_224")
}

fn build_config(a: &Args) -> anyhow::Result<TrainConfig> {
    let mut cfg = base_config(a)?;
    apply_flags(&mut cfg, a)?;
    let unseen = a.recipe == Some(Recipe::Unseen);
    if !a.shared_world.is_empty() && a.cross_drive.is_none() && !unseen {
        return Err(usage(
            "--shared-world is for cross-drive pairs: give --cross-drive P (or --recipe unseen)",
        ));
    }
    if unseen {
        // What the recipe derives from the epochs and the worlds, unless a flag set it.
        if a.average_from.is_none() {
            cfg.average_from = Some((cfg.epochs - cfg.epochs / 4).max(1));
        }
        if a.cross_drive.is_none() && !a.shared_world.is_empty() {
            cfg.cross_drive = Some(cross_drive(UNSEEN_CROSS_DRIVE, &a.shared_world));
        }
        cfg.check().map_err(usage)?;
    }
    Ok(cfg)
}

/// The unseen recipe's share of cross-drive pairs.
const UNSEEN_CROSS_DRIVE: f32 = 0.25;

/// Cross-drive pairs: `share` of the pairs, partners within the drives of each world.
fn cross_drive(share: f32, worlds: &[String]) -> CrossDrive {
    CrossDrive {
        share,
        worlds: worlds
            .iter()
            .map(|w| w.split(',').map(|s| s.trim().to_string()).collect())
            .collect(),
        radius_m: CrossDrive::DEFAULT_RADIUS_M,
        max_heading_deg: CrossDrive::DEFAULT_MAX_HEADING_DEG,
    }
}

/// The run's own config with the flags applied; refused when anything but --epochs
/// would change (a resumed run repeats the run it continues).
fn resume_config(a: &Args, run: &std::path::Path) -> anyhow::Result<(TrainConfig, TrainData)> {
    let fixed = [
        (!a.frames.is_empty(), "--frames"),
        (a.frames_list.is_some(), "--frames-list"),
        (!a.val_frames.is_empty(), "--val-frames"),
        (a.out.is_some(), "--out"),
        (a.config.is_some(), "--config"),
        (a.model.is_some(), "--model"),
        (a.recipe.is_some(), "--recipe"),
        (!a.shared_world.is_empty(), "--shared-world"),
        (a.init_camera.is_some(), "--init-camera"),
        (a.init_lidar.is_some(), "--init-lidar"),
        (a.init_release.is_some(), "--init-release"),
    ];
    if let Some((_, flag)) = fixed.iter().find(|(given, _)| *given) {
        return Err(usage(format!(
            "{flag} cannot be given with --resume: {} fixes it (start a new run to change it)",
            run.join("config.json").display()
        )));
    }
    let previous = CheckpointConfig::read(run).context("--resume")?;
    let mut cfg = previous.train.clone();
    apply_flags(&mut cfg, a)?;
    if let Some(change) = cfg.resume_change(&previous.train) {
        return Err(usage(format!(
            "--resume {}: a flag says {change}; only --epochs may change",
            run.display()
        )));
    }
    let data = TrainData {
        train_files: previous.train_files,
        val_files: previous.val_files,
    };
    Ok((cfg, data))
}

/// The flags that override single settings.
fn apply_flags(cfg: &mut TrainConfig, a: &Args) -> anyhow::Result<()> {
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
    set!(
        cfg.model.camera_input,
        a.camera_input_size.or(a.camera_input).map(ImageSize::hw)
    );
    set!(
        cfg.model.lidar_input,
        a.lidar_input_size.or(a.lidar_input).map(ImageSize::hw)
    );
    set!(cfg.lr_camera, a.lr_camera);
    set!(cfg.lr_lidar, a.lr_lidar);
    set!(cfg.lr_head, a.lr_head);
    set!(cfg.weight_decay_encoders, a.weight_decay);
    set!(cfg.model.dropout, a.head_dropout);
    set!(cfg.lr_schedule, a.lr_schedule);
    set!(cfg.seed, a.seed);
    set!(cfg.val_fraction, a.val_fraction);
    set!(cfg.workers, a.workers);
    set!(cfg.cache_mb, a.cache_mb);
    if a.max_steps.is_some() {
        cfg.max_steps_per_epoch = a.max_steps;
    }
    match a.pooling {
        None => {}
        Some(PoolingArg::Average) => cfg.model.pooling = Pooling::Average,
        Some(PoolingArg::Gem) => cfg.model.pooling = Pooling::Gem { p: a.gem_p },
        Some(PoolingArg::Netvlad) => {
            cfg.model.pooling = Pooling::Netvlad {
                clusters: a.vlad_clusters,
            }
        }
    }
    if a.average_from.is_some() {
        cfg.average_from = a.average_from;
    }
    if let Some(weight) = a.range_prediction {
        cfg.model.range_prediction = Some(RangePrediction {
            weight,
            cell: RangePrediction::DEFAULT_CELL,
        });
    }
    if a.batch_drives.is_some() {
        cfg.batch_drives = a.batch_drives;
    }
    if a.positive_radius.is_some() {
        cfg.positive_radius_m = a.positive_radius;
    }
    if let Some(share) = a.cross_drive {
        cfg.cross_drive = Some(cross_drive(share, &a.shared_world));
    }
    if let Some(s) = &a.lidar_augment {
        cfg.input.lidar_augment = parse_lidar_augment(s).ok_or_else(|| {
            usage(format!(
                "--lidar-augment '{s}': want roll_px,range_jitter,point_dropout, e.g. 8,0.01,0.05"
            ))
        })?;
    }
    if let Some(p) = a.mirror {
        cfg.input.mirror = p;
    }
    if let Some(p) = a.camera_shadows {
        cfg.input.camera_shadows = p;
    }
    if let Some(n) = a.camera_normalise {
        cfg.input.camera_normalise = n;
    }
    let (camera, dropout) = match a.augment {
        None => (cfg.input.camera_augment, cfg.input.coarse_dropout),
        Some(Augment::None) => (CameraAugment::NONE, CoarseDropout::NONE),
        Some(Augment::Dropout) => (CameraAugment::NONE, CoarseDropout::RELEASE),
        Some(Augment::Strong) => (CameraAugment::STRONG, CoarseDropout::RELEASE),
        Some(Augment::Camera) => (CameraAugment::STRONG, CoarseDropout::NONE),
    };
    (cfg.input.camera_augment, cfg.input.coarse_dropout) = (camera, dropout);
    if let Some(s) = &a.camera_augment {
        cfg.input.camera_augment = parse_camera_augment(s).ok_or_else(|| {
            usage(format!(
                "--camera-augment '{s}': want six numbers >= 0, jitter,hue,gamma,grey,scale,shift \
                 with hue <= 0.5, gamma >= 1, grey <= 1, e.g. 0.5,0.05,1.5,0.2,0.08,0.06"
            ))
        })?;
    }
    cfg.check().map_err(usage)?;
    Ok(())
}

mod replicas;
pub use replicas::{coordinator_port, ReplicaArgs};

#[cfg(test)]
mod tests;
