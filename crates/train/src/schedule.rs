//! The learning-rate schedule and the optimisers: the release's three AdamW groups
//! (camera encoder, LiDAR encoder, heads) under PyTorch's ReduceLROnPlateau, or a cosine
//! decay over the run.

use burn::optim::adaptor::OptimizerAdaptor;
use burn::tensor::backend::AutodiffBackend;
use liploc_checkpoint::{LrSchedule, TrainConfig};
use liploc_kernels::FusedAdamW;
use liploc_model::LipLoc;
use serde::{Deserialize, Serialize};

/// PyTorch's ReduceLROnPlateau (mode min, relative threshold 1e-4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plateau {
    pub best: f64,
    pub bad_epochs: usize,
    /// Multiplier applied to every group's base learning rate.
    pub scale: f64,
}

impl Plateau {
    pub fn new() -> Self {
        Plateau {
            best: f64::INFINITY,
            bad_epochs: 0,
            scale: 1.0,
        }
    }

    pub fn step(&mut self, metric: f64, patience: usize, factor: f64) {
        if metric < self.best * (1.0 - 1e-4) {
            self.best = metric;
            self.bad_epochs = 0;
        } else {
            self.bad_epochs += 1;
            if self.bad_epochs > patience {
                self.scale *= factor;
                self.bad_epochs = 0;
            }
        }
    }

    /// The three groups' learning rates now: camera, LiDAR, heads.
    pub fn learning_rates(&self, cfg: &TrainConfig) -> [f64; 3] {
        [cfg.lr_camera, cfg.lr_lidar, cfg.lr_head].map(|lr| lr * self.scale)
    }
}

/// The three groups' learning rates for `epoch` (0-based) of the run: the plateau's scale,
/// or the cosine's factor (see [`LrSchedule::Cosine`]).
pub fn learning_rates(plateau: &Plateau, cfg: &TrainConfig, epoch: usize) -> [f64; 3] {
    match cfg.lr_schedule {
        LrSchedule::Plateau => plateau.learning_rates(cfg),
        LrSchedule::Cosine => {
            let f = cosine_factor(epoch, cfg.epochs);
            [cfg.lr_camera, cfg.lr_lidar, cfg.lr_head].map(|lr| lr * f)
        }
    }
}

fn cosine_factor(epoch: usize, epochs: usize) -> f64 {
    0.5 * (1.0 + (std::f64::consts::PI * epoch as f64 / epochs.max(1) as f64).cos())
}

impl Default for Plateau {
    fn default() -> Self {
        Self::new()
    }
}

pub(crate) type Adam<B> = OptimizerAdaptor<FusedAdamW, LipLoc<B>, B>;

/// One AdamW per parameter group.
#[derive(Clone)]
pub struct Optimizers<B: AutodiffBackend> {
    pub(crate) camera: Adam<B>,
    pub(crate) lidar: Adam<B>,
    pub(crate) heads: Adam<B>,
}

pub fn optimizers<B: AutodiffBackend>(cfg: &TrainConfig) -> Optimizers<B> {
    // PyTorch AdamW defaults (eps 1e-8); the release decays the heads only.
    let adamw = |weight_decay: f64| {
        OptimizerAdaptor::from(FusedAdamW::new(0.9, 0.999, 1e-8, weight_decay as f32))
    };
    Optimizers {
        camera: adamw(cfg.weight_decay_encoders),
        lidar: adamw(cfg.weight_decay_encoders),
        heads: adamw(cfg.weight_decay_head),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_falls_by_half_a_cosine_and_ignores_the_plateau() {
        let mut cfg = TrainConfig::new(
            liploc_model::ModelConfig::new("resnet_nano").unwrap(),
            liploc_model::transforms::InputConfig::liploc(),
        );
        (cfg.epochs, cfg.lr_camera, cfg.lr_lidar, cfg.lr_head) = (4, 1e-3, 2e-3, 4e-3);
        let mut cut = Plateau::new();
        cut.scale = 0.1;
        // 0.5 (1 + cos(pi e / 4)) for e = 0..3: 1, 0.853553, 0.5, 0.146447.
        cfg.lr_schedule = LrSchedule::Cosine;
        for (e, f) in [
            (0, 1.0),
            (1, 0.853_553_390_6),
            (2, 0.5),
            (3, 0.146_446_609_4),
        ] {
            let got = learning_rates(&cut, &cfg, e);
            for (g, base) in got.iter().zip([1e-3, 2e-3, 4e-3]) {
                assert!((g - base * f).abs() < 1e-12, "epoch {e}: {got:?}");
            }
        }
        // The plateau schedule is the plateau's scale at every epoch.
        cfg.lr_schedule = LrSchedule::Plateau;
        let got = learning_rates(&cut, &cfg, 3);
        for (g, want) in got.iter().zip([1e-4, 2e-4, 4e-4]) {
            assert!((g - want).abs() < 1e-15, "{got:?}");
        }
    }

    #[test]
    fn plateau_cuts_after_patience_bad_epochs() {
        let mut p = Plateau::new();
        p.step(1.0, 1, 0.5);
        p.step(1.0, 1, 0.5); // bad 1 (not below 1.0 * (1 - 1e-4))
        assert_eq!((p.bad_epochs, p.scale), (1, 1.0));
        p.step(0.99995, 1, 0.5); // within the relative threshold: bad 2 > patience -> cut
        assert_eq!((p.bad_epochs, p.scale), (0, 0.5));
        p.step(0.5, 1, 0.5);
        assert_eq!((p.best, p.bad_epochs, p.scale), (0.5, 0, 0.5));
    }
}
