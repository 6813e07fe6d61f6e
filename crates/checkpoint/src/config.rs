//! `config.json` and `metrics.jsonl` of a run directory.

use liploc_core::format::FormatTag;
use liploc_core::provenance::InputHash;
use liploc_core::{Error, Result};
use liploc_io::atomic::write_atomic;
use liploc_model::transforms::InputConfig;
use liploc_model::{ModelConfig, Temperature};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const CHECKPOINT_FORMAT: FormatTag = FormatTag::new("liploc.checkpoint", 1);

/// Every training parameter; defaults are the release's numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub model: ModelConfig,
    pub input: InputConfig,
    pub epochs: usize,
    pub batch_size: usize,
    pub lr_camera: f64,
    pub lr_lidar: f64,
    pub lr_head: f64,
    pub weight_decay_head: f64,
    /// AdamW's decoupled weight decay of the two encoders (the release: none; absent in
    /// configs from before the setting: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub weight_decay_encoders: f64,
    pub plateau_patience: usize,
    pub plateau_factor: f64,
    /// How the learning rates move over the epochs (absent in configs from before the
    /// setting: the release's plateau schedule).
    #[serde(default, skip_serializing_if = "LrSchedule::is_plateau")]
    pub lr_schedule: LrSchedule,
    /// Validation: this fraction of the training frames (release: 0.2, seed 42) unless
    /// `val_frames` names held-out files.
    pub val_fraction: f64,
    pub val_seed: u64,
    pub seed: u64,
    pub workers: usize,
    pub prefetch: usize,
    pub cache_mb: usize,
    /// Stop an epoch after this many steps (smoke runs, benchmarks).
    pub max_steps_per_epoch: Option<usize>,
    /// Multi-positive InfoNCE: frames of one file within this distance (m, ground plane)
    /// are positives of each other (absent in configs from before the setting: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub positive_radius_m: Option<f64>,
    /// Batch composition: each batch holds `batch_size / k` frames of each of `k` frames
    /// files (hard negatives: other places of one drive) instead of a random draw over all
    /// files (absent in configs from before the setting: random).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub batch_drives: Option<usize>,
    /// Weight averaging: from the end of this epoch (1-based) on, the run's best weights
    /// are the mean of the weights after each epoch since (absent: the best epoch's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub average_from: Option<usize>,
    /// Cross-drive pairs: some training pairs take their LiDAR scan from another drive of
    /// the same place (absent in configs from before the setting: every pair its own).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cross_drive: Option<CrossDrive>,
}

/// The learning-rate schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LrSchedule {
    /// The release's: PyTorch's ReduceLROnPlateau on the validation loss.
    #[default]
    Plateau,
    /// Half a cosine from the base rates at the first epoch towards 0 after the last,
    /// set per epoch: `0.5 (1 + cos(pi e / E))` for epoch e of E.
    Cosine,
}

liploc_core::named!(
    LrSchedule,
    "learning-rate schedule",
    Plateau => "plateau": "ReduceLROnPlateau on the validation loss (the release)",
    Cosine => "cosine": "half a cosine to 0 over the epochs",
);

impl LrSchedule {
    fn is_plateau(&self) -> bool {
        *self == LrSchedule::Plateau
    }
}

/// Pairs across drives: a camera image with the scan of another drive at the same place
/// (other lane, other parked cars), as a map made on another day meets it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CrossDrive {
    /// The share of training pairs (0 to 1) that take another drive's scan, when one lies
    /// near.
    pub share: f32,
    /// Groups of sequences whose poses are in one world frame (the drives of one town).
    pub worlds: Vec<Vec<String>>,
    /// A partner scan lies within this distance (m, ground plane) ...
    pub radius_m: f64,
    /// ... and its drive heads within this angle (degrees) of the camera's.
    pub max_heading_deg: f64,
}

impl CrossDrive {
    /// Partners within 3 m (a lane and a half to the side, a few frames along) heading
    /// within 30 degrees: the same view of the same street.
    pub const DEFAULT_RADIUS_M: f64 = 3.0;
    pub const DEFAULT_MAX_HEADING_DEG: f64 = 30.0;
}

impl TrainConfig {
    pub fn new(model: ModelConfig, input: InputConfig) -> Self {
        TrainConfig {
            model,
            input,
            epochs: 50,
            batch_size: 32,
            lr_camera: 1e-5,
            lr_lidar: 1e-4,
            lr_head: 1e-3,
            weight_decay_head: 1e-3,
            weight_decay_encoders: 0.0,
            lr_schedule: LrSchedule::Plateau,
            plateau_patience: 1,
            plateau_factor: 0.8,
            val_fraction: 0.2,
            val_seed: 42,
            seed: 0,
            workers: 2,
            prefetch: 4,
            cache_mb: 4096,
            max_steps_per_epoch: None,
            positive_radius_m: None,
            batch_drives: None,
            average_from: None,
            cross_drive: None,
        }
    }
}

impl TrainConfig {
    /// Why a run cannot start with these settings (naming the setting), if it cannot. A
    /// config read from a file reaches here without the command line's checks.
    pub fn check(&self) -> Result<(), String> {
        self.model.validate()?;
        if !(self.val_fraction > 0.0 && self.val_fraction < 1.0) {
            return Err(format!(
                "val_fraction {} is not between 0 and 1 (exclusive)",
                self.val_fraction
            ));
        }
        if let Temperature::Fixed { t } = self.model.temperature {
            if !(t > 0.0 && t.is_finite()) {
                return Err(format!("temperature {t} must be positive"));
            }
        }
        for (name, lr) in [
            ("lr_camera", self.lr_camera),
            ("lr_lidar", self.lr_lidar),
            ("lr_head", self.lr_head),
            ("weight_decay_head", self.weight_decay_head),
            ("weight_decay_encoders", self.weight_decay_encoders),
        ] {
            if !(lr >= 0.0 && lr.is_finite()) {
                return Err(format!("{name} {lr} must be a finite number >= 0"));
            }
        }
        if !(self.plateau_factor > 0.0 && self.plateau_factor <= 1.0) {
            return Err(format!(
                "plateau_factor {} must be in (0, 1]",
                self.plateau_factor
            ));
        }
        if self.workers == 0 || self.prefetch == 0 {
            return Err("workers and prefetch must be at least 1".into());
        }
        let m = self.input.mirror;
        if !(0.0..=1.0).contains(&m) {
            return Err(format!("mirror probability {m} must be in [0, 1]"));
        }
        if let Some(k) = self.batch_drives {
            let per_drive = self.batch_size / k.max(1);
            if k == 0 || !self.batch_size.is_multiple_of(k) || per_drive < 2 {
                return Err(format!(
                    "batch_drives {k} must divide the batch size {} into groups of at least 2",
                    self.batch_size
                ));
            }
        }
        if let Some(n) = self.average_from {
            if n == 0 || n > self.epochs {
                return Err(format!(
                    "average_from {n} must be an epoch of the run, 1 to {}",
                    self.epochs
                ));
            }
        }
        if let Some(c) = &self.cross_drive {
            c.check()?;
        }
        if let Some(r) = self.positive_radius_m {
            if !(r >= 0.0 && r.is_finite()) {
                return Err(format!(
                    "positive radius {r} m must be a finite number >= 0"
                ));
            }
            if self.model.loss != liploc_model::LossKind::Infonce {
                return Err(format!(
                    "a positive radius needs the infonce loss, not {:?}",
                    self.model.loss
                ));
            }
        }
        Ok(())
    }
}

impl CrossDrive {
    fn check(&self) -> std::result::Result<(), String> {
        if !(0.0..=1.0).contains(&self.share) {
            return Err(format!(
                "cross-drive share {} must be in [0, 1]",
                self.share
            ));
        }
        if !(self.radius_m > 0.0 && self.radius_m.is_finite()) {
            return Err(format!(
                "cross-drive radius {} m must be a finite number > 0",
                self.radius_m
            ));
        }
        if !(0.0..=180.0).contains(&self.max_heading_deg) {
            return Err(format!(
                "cross-drive heading {} must be 0 to 180 degrees",
                self.max_heading_deg
            ));
        }
        let mut seen = std::collections::BTreeSet::new();
        for world in &self.worlds {
            if world.len() < 2 {
                return Err(format!(
                    "a shared world needs two drives or more, not {world:?}"
                ));
            }
            for s in world {
                if !seen.insert(s) {
                    return Err(format!("sequence {s} is named in two shared worlds"));
                }
            }
        }
        if self.worlds.is_empty() {
            return Err("cross-drive pairs need a shared world (--shared-world)".into());
        }
        Ok(())
    }
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// A setting that a resumed run would change, refused by [`TrainConfig::resume_change`].
#[derive(Debug, Clone, PartialEq)]
pub struct ResumeChange {
    /// Dotted key of the first differing setting, e.g. `model.pooling`.
    pub key: String,
    pub was: serde_json::Value,
    pub now: serde_json::Value,
}

impl std::fmt::Display for ResumeChange {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} would change ({} -> {})",
            self.key, self.was, self.now
        )
    }
}

impl TrainConfig {
    /// The resume rule: a resumed run repeats the run it continues, so only `epochs` may
    /// differ from the `previous` run's settings. The first other difference, if any.
    pub fn resume_change(&self, previous: &TrainConfig) -> Option<ResumeChange> {
        let same_epochs = TrainConfig {
            epochs: previous.epochs,
            ..self.clone()
        };
        if same_epochs == *previous {
            return None;
        }
        let was = serde_json::to_value(previous).expect("a config serialises");
        let now = serde_json::to_value(&same_epochs).expect("a config serialises");
        let key = liploc_core::json::differing_key(&was, &now).unwrap_or_else(|| "?".into());
        Some(ResumeChange {
            was: liploc_core::json::lookup(&was, &key).clone(),
            now: liploc_core::json::lookup(&now, &key).clone(),
            key,
        })
    }
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_loss: f64,
    pub lr_camera: f64,
    pub lr_lidar: f64,
    pub lr_head: f64,
    pub logit_scale: f64,
    /// Mean pairwise cosine of validation embeddings (near 1 = collapsed).
    pub mean_cosine_camera: f64,
    pub mean_cosine_lidar: f64,
    /// In-batch top-1 accuracy on validation batches, LiDAR->camera and camera->LiDAR.
    pub top1_lidar_to_camera: f64,
    pub top1_camera_to_lidar: f64,
    /// Recall@1 at 20 m of the validation frames (camera -> LiDAR), when they have poses.
    pub val_recall1_2d3d: Option<f64>,
    pub pairs_per_s: f64,
    pub seconds: f64,
    pub collapsed: bool,
}

/// What `config.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointConfig {
    pub format: String,
    pub tool_version: String,
    pub train: TrainConfig,
    pub preprocessing: serde_json::Value,
    pub ground_axes: [usize; 2],
    pub inputs: Vec<InputHash>,
    pub train_files: Vec<PathBuf>,
    pub val_files: Vec<PathBuf>,
    pub epoch: usize,
    pub best_metric: f64,
    pub best_metric_name: String,
    pub best_epoch: usize,
    pub model_blake3: String,
    /// The replicas the run trained on, when more than one (absent: one device).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_parallel: Option<DataParallel>,
    /// The trained run this one started from (`liploc-train --from`: adapted to the
    /// mapped area), absent for a run trained from its initial weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_run: Option<BaseRun>,
}

/// The run an adapted run started from: where it was, and which weights it had then.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BaseRun {
    pub run: PathBuf,
    /// BLAKE3 of the base run's `model.safetensors`, the adapted run's initial weights.
    pub model_blake3: String,
    /// The epochs the base run had trained.
    pub epochs: usize,
}

/// A data-parallel run's layout, as its last epoch ran.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DataParallel {
    /// Replicas in all (devices x nodes); each held `batch_size / replicas` of a batch.
    pub replicas: usize,
    pub nodes: usize,
    /// Which negatives the contrastive loss saw: "gathered" (every replica's, the whole
    /// batch, as on one device).
    pub negatives: String,
}

impl CheckpointConfig {
    /// Read `RUN/config.json`, refusing another format or version.
    pub fn read(run_dir: &Path) -> Result<Self> {
        let path = run_dir.join("config.json");
        let text = liploc_io::error::read_text(&path)?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::invalid(&path, format!("not JSON: {e}")))?;
        let found = v["format"].as_str().unwrap_or("none");
        let (name, version) = found.split_once('/').unwrap_or((found, "?"));
        CHECKPOINT_FORMAT.check(&path, name, version)?;
        serde_json::from_value(v)
            .map_err(|e| Error::invalid(&path, format!("bad checkpoint config: {e}")))
    }

    /// Write `RUN/config.json` atomically.
    pub fn write(&self, run_dir: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).expect("a config serialises");
        write_atomic(&run_dir.join("config.json"), text.as_bytes())
    }
}

impl EpochMetrics {
    /// Write the whole history as `RUN/metrics.jsonl`, atomically.
    pub fn write_all(run_dir: &Path, history: &[EpochMetrics]) -> Result<()> {
        let lines: String = history
            .iter()
            .map(|m| serde_json::to_string(m).expect("metrics serialise") + "\n")
            .collect();
        write_atomic(&run_dir.join("metrics.jsonl"), lines.as_bytes())
    }

    /// Read `RUN/metrics.jsonl`.
    pub fn read_all(run_dir: &Path) -> Result<Vec<EpochMetrics>> {
        let path = run_dir.join("metrics.jsonl");
        liploc_io::error::read_text(&path)?
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(i, l)| {
                serde_json::from_str(l)
                    .map_err(|e| Error::invalid(&path, format!("line {}: {e}", i + 1)))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedules_are_named_once() {
        liploc_core::names::assert_names_round_trip::<LrSchedule>();
    }

    #[test]
    fn check_names_the_bad_setting() {
        let ok = TrainConfig::new(
            ModelConfig::new("vit_nano").unwrap(),
            InputConfig::release(),
        );
        assert_eq!(ok.check(), Ok(()));
        let mut c = ok.clone();
        c.val_fraction = 1.5;
        assert!(c.check().unwrap_err().contains("val_fraction 1.5"));
        let mut c = ok.clone();
        c.model.temperature = Temperature::Fixed { t: 0.0 };
        assert!(c.check().unwrap_err().contains("temperature 0"));
        let mut c = ok.clone();
        c.lr_head = f64::NAN;
        assert!(c.check().unwrap_err().contains("lr_head"));
        let mut c = ok.clone();
        c.workers = 0;
        assert!(c.check().unwrap_err().contains("workers"));
        let mut c = ok.clone();
        c.input.mirror = 1.5;
        assert!(c.check().unwrap_err().contains("mirror probability 1.5"));
        // Batches by drive: K must cut the batch (32) into equal groups of at least 2.
        for (k, fits) in [
            (1, true),
            (4, true),
            (16, true),
            (0, false),
            (3, false),
            (32, false),
        ] {
            let mut c = ok.clone();
            c.batch_drives = Some(k);
            assert_eq!(c.check().is_ok(), fits, "batch_drives {k}");
        }
        // Cross-drive pairs: a share, and worlds of two drives or more, each drive in one.
        let world = |s: &[&str]| s.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let cross = CrossDrive {
            share: 0.5,
            worlds: vec![world(&["10", "20"]), world(&["11", "21", "31"])],
            radius_m: 3.0,
            max_heading_deg: 30.0,
        };
        let with = |c: CrossDrive| TrainConfig {
            cross_drive: Some(c),
            ..ok.clone()
        };
        assert_eq!(with(cross.clone()).check(), Ok(()));
        for (bad, says) in [
            (
                CrossDrive {
                    share: 1.5,
                    ..cross.clone()
                },
                "share 1.5",
            ),
            (
                CrossDrive {
                    radius_m: 0.0,
                    ..cross.clone()
                },
                "radius 0",
            ),
            (
                CrossDrive {
                    max_heading_deg: 200.0,
                    ..cross.clone()
                },
                "heading 200",
            ),
            (
                CrossDrive {
                    worlds: vec![],
                    ..cross.clone()
                },
                "--shared-world",
            ),
            (
                CrossDrive {
                    worlds: vec![world(&["10"])],
                    ..cross.clone()
                },
                "two drives",
            ),
            (
                CrossDrive {
                    worlds: vec![world(&["10", "20"]), world(&["20", "30"])],
                    ..cross.clone()
                },
                "20 is named in two",
            ),
        ] {
            let err = with(bad).check().unwrap_err();
            assert!(err.contains(says), "{err}");
        }
    }

    #[test]
    fn resume_may_change_the_epochs_only() {
        let was = TrainConfig::new(
            ModelConfig::new("resnet_nano").unwrap(),
            InputConfig::liploc(),
        );
        let mut now = was.clone();
        now.epochs += 10;
        assert_eq!(now.resume_change(&was), None);
        now.input.mirror = 0.5;
        let change = now.resume_change(&was).expect("mirror differs");
        assert_eq!(change.key, "input.mirror");
        assert_eq!((change.was, change.now), (0.0.into(), 0.5.into()));
        let mut now = was.clone();
        now.model.pooling = liploc_model::Pooling::Gem { p: 3.0 };
        assert!(now
            .resume_change(&was)
            .unwrap()
            .key
            .starts_with("model.pooling"));
    }
}
