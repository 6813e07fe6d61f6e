//! What a run reports as it goes: the observer the binary draws progress with, and the
//! run directory's `metrics.jsonl`, `loss.svg` and `lr.svg`.

use liploc_checkpoint::EpochMetrics;
use liploc_core::Result;
use liploc_io::atomic::write_atomic;
use liploc_metrics::plot::{line_plot_svg, Series};
use std::path::Path;

/// Callbacks the binary uses for progress and messages (the library never prints).
pub trait Observer {
    fn epoch_start(&mut self, _epoch: usize, _steps: usize) {}
    fn step(&mut self, _loss: f64, _pairs_per_s: f64) {}
    fn epoch_end(&mut self, _m: &EpochMetrics) {}
    fn warn(&mut self, _message: &str) {}
    /// What the run found in its data before the first epoch (cross-drive pairs, ...).
    fn info(&mut self, _message: &str) {}
    /// Whether to stop after the current step (a scheduler's SIGTERM): the run keeps its
    /// last complete epoch on disk and [`crate::train`] returns `Error::Stopped`.
    fn should_stop(&mut self) -> bool {
        false
    }
}

/// An observer that ignores everything (tests, benchmarks).
pub struct Silent;
impl Observer for Silent {}

/// `metrics.jsonl` and the two plots, from the whole history.
pub fn write_logs(out: &Path, history: &[EpochMetrics]) -> Result<()> {
    EpochMetrics::write_all(out, history)?;
    let pts = |f: &dyn Fn(&EpochMetrics) -> f64| {
        history
            .iter()
            .map(|m| (m.epoch as f64, f(m)))
            .collect::<Vec<_>>()
    };
    let loss = line_plot_svg(
        "loss",
        "epoch",
        "loss per pair (nats)",
        &[
            Series {
                name: "train",
                points: pts(&|m| m.train_loss),
            },
            Series {
                name: "validation",
                points: pts(&|m| m.val_loss),
            },
        ],
        false,
    );
    write_atomic(&out.join("loss.svg"), loss.as_bytes())?;
    let lr = line_plot_svg(
        "learning rate",
        "epoch",
        "learning rate (per step)",
        &[
            Series {
                name: "camera encoder",
                points: pts(&|m| m.lr_camera),
            },
            Series {
                name: "lidar encoder",
                points: pts(&|m| m.lr_lidar),
            },
            Series {
                name: "heads",
                points: pts(&|m| m.lr_head),
            },
        ],
        true,
    );
    write_atomic(&out.join("lr.svg"), lr.as_bytes())
}

/// The warning for an epoch whose embeddings look collapsed, with what to try.
pub fn collapse_warning(epoch: usize, cosine: [f64; 2], normalized: bool) -> String {
    let hint = if normalized {
        "early epochs often look like this; if it persists, lower the learning rates or add data"
    } else {
        "the release recipe (unnormalised, temperature 1) does this on small data: try --recipe liploc"
    };
    format!(
        "epoch {epoch}: embeddings look collapsed (mean pairwise cosine camera {:.3}, lidar {:.3}); {hint}",
        cosine[0], cosine[1]
    )
}
