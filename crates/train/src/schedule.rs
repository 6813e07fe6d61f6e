//! The learning-rate schedule and the optimisers: the release's three AdamW groups
//! (camera encoder, LiDAR encoder, heads) under PyTorch's ReduceLROnPlateau.

use crate::adamw::FusedAdamW;
use burn::optim::adaptor::OptimizerAdaptor;
use burn::tensor::backend::AutodiffBackend;
use liploc_checkpoint::TrainConfig;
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

impl Default for Plateau {
    fn default() -> Self {
        Self::new()
    }
}

pub(crate) type Adam<B> = OptimizerAdaptor<FusedAdamW, LipLoc<B>, B>;

/// One AdamW per parameter group.
pub struct Optimizers<B: AutodiffBackend> {
    pub(crate) camera: Adam<B>,
    pub(crate) lidar: Adam<B>,
    pub(crate) heads: Adam<B>,
}

pub fn optimizers<B: AutodiffBackend>(cfg: &TrainConfig) -> Optimizers<B> {
    // PyTorch AdamW defaults (eps 1e-8); weight decay only on the heads, as the release.
    let adamw = |weight_decay: f64| {
        OptimizerAdaptor::from(FusedAdamW::new(0.9, 0.999, 1e-8, weight_decay as f32))
    };
    Optimizers {
        camera: adamw(0.0),
        lidar: adamw(0.0),
        heads: adamw(cfg.weight_decay_head),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
