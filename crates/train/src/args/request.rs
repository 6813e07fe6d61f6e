//! How `liploc-train`'s flags become a request: the recipe's defaults (or a `--config`),
//! then each flag over them; with `--resume`, the run's own config (only `--epochs` may
//! change).

use anyhow::Context;
use liploc_checkpoint::{CheckpointConfig, CrossDrive};
use liploc_cli::{usage, ImageSize};
use liploc_model::transforms::{CameraAugment, CoarseDropout};
use liploc_model::{Pooling, RangePrediction, Temperature};
use liploc_train::{InitWeights, Start, TrainConfig, TrainData};
use std::path::PathBuf;

use super::recipe::{Recipe, RecipeDefaults};
use super::{parse_camera_augment, parse_lidar_augment, Args, Augment, PoolingArg};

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
        let cfg = match &a.from {
            Some(base) => adapted_config(a, base)?,
            None => build_config(a)?,
        };
        (cfg, out, start, data)
    };
    let init = InitWeights {
        camera: a.init_camera.clone(),
        lidar: a.init_lidar.clone(),
        full: a.init_release.clone(),
        run: a.from.clone(),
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
        None => {
            let r = recipe(a);
            let model = (r.model)(model_name(a)).ok_or_else(|| usage("unknown model"))?;
            let mut c = TrainConfig::new(model, (r.input)());
            if let Some(camera) = r.camera_augment {
                c.input.camera_augment = camera;
            }
            if let Some(dropout) = r.coarse_dropout {
                c.input.coarse_dropout = dropout;
            }
            c
        }
    })
}

fn recipe(a: &Args) -> RecipeDefaults {
    a.recipe.unwrap_or(Recipe::Liploc).defaults()
}

fn model_name(a: &Args) -> &str {
    a.model.as_deref().unwrap_or("vit_small_patch16_224")
}

pub(super) fn build_config(a: &Args) -> anyhow::Result<TrainConfig> {
    let mut cfg = base_config(a)?;
    apply_flags(&mut cfg, a)?;
    // What the recipe derives from the epochs and the worlds, unless a flag set it.
    let r = recipe(a);
    if !a.shared_world.is_empty() && a.cross_drive.is_none() {
        let share = r.cross_drive_share.ok_or_else(|| {
            usage("--shared-world is for cross-drive pairs: give --cross-drive P (or --recipe unseen)")
        })?;
        cfg.cross_drive = Some(cross_drive(share, &a.shared_world));
    }
    if r.average_last_quarter && a.average_from.is_none() {
        cfg.average_from = Some((cfg.epochs - cfg.epochs / 4).max(1));
    }
    cfg.check().map_err(usage)?;
    Ok(cfg)
}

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

/// Adaptation's schedule over the base run's settings (measured on the generalisation
/// benchmark's held-out towns, docs/results/adaptation.md): 30 epochs, weights averaged
/// over the last third; the LiDAR encoder and the heads at the base run's rates, the
/// camera encoder at a hundredth of its rate. The map drive shows the place under one
/// light: a camera encoder taught on it forgets other light, which later queries have.
const ADAPT_EPOCHS: usize = 30;
const ADAPT_CAMERA_LR_FACTOR: f64 = 0.01;

/// The config of a run adapted from `base`: the base run's model and transforms, the
/// adaptation schedule, then the flags that do not change the model.
fn adapted_config(a: &Args, base: &std::path::Path) -> anyhow::Result<TrainConfig> {
    let fixed = [
        (
            a.camera_input_size.is_some() || a.camera_input.is_some(),
            "--camera-input-size",
        ),
        (
            a.lidar_input_size.is_some() || a.lidar_input.is_some(),
            "--lidar-input-size",
        ),
        (a.loss.is_some(), "--loss"),
        (a.temperature.is_some(), "--temperature"),
        (a.pooling.is_some(), "--pooling"),
        (a.range_prediction.is_some(), "--range-prediction"),
        (a.head_dropout.is_some(), "--head-dropout"),
        (a.init_camera.is_some(), "--init-camera"),
        (a.init_lidar.is_some(), "--init-lidar"),
        (a.init_release.is_some(), "--init-release"),
    ];
    if let Some((_, flag)) = fixed.iter().find(|(given, _)| *given) {
        return Err(usage(format!(
            "{flag} cannot be given with --from: the model of {} fixes it",
            base.display()
        )));
    }
    let mut cfg = CheckpointConfig::read(base).context("--from")?.train;
    cfg.epochs = ADAPT_EPOCHS;
    cfg.lr_camera *= ADAPT_CAMERA_LR_FACTOR;
    // The base run's data-dependent settings: the map drive is one drive, maybe unposed.
    (cfg.average_from, cfg.cross_drive, cfg.batch_drives) = (None, None, None);
    (cfg.positive_radius_m, cfg.max_steps_per_epoch) = (None, None);
    apply_flags(&mut cfg, a)?;
    if !a.shared_world.is_empty() && a.cross_drive.is_none() {
        return Err(usage(
            "--shared-world is for cross-drive pairs: give --cross-drive P",
        ));
    }
    if a.average_from.is_none() {
        cfg.average_from = Some((cfg.epochs - cfg.epochs / 3).max(1));
    }
    cfg.check().map_err(usage)?;
    Ok(cfg)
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
        (a.from.is_some(), "--from"),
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
