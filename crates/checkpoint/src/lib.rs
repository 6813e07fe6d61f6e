//! The run directory of liploc-train (`liploc.checkpoint/1`), read by liploc-embed and
//! liploc-export and written by liploc-train:
//!
//! ```text
//! RUN/config.json          CheckpointConfig: format, training config, preprocessing, inputs, best epoch
//! RUN/model.safetensors    best weights under the release's key names (+ logit_scale)
//! RUN/last.safetensors     weights after the last completed epoch
//! RUN/metrics.jsonl        one EpochMetrics per line
//! RUN/loss.svg, lr.svg     plots
//! RUN/state/latest         name of the newest state directory
//! RUN/state/epoch-NNNN/    what --resume needs (model and optimiser records, state.json)
//! ```
//!
//! Every file is written atomically and a state directory is renamed into place whole, so
//! a kill at any moment loses at most the epoch in progress. This crate needs burn only to
//! build the model a checkpoint's weights load into; what goes into the state directory is
//! the trainer's business ([`StateDir`] stores named byte blobs).

mod config;
mod encode;
mod state;
mod weights;

pub use config::{
    BaseRun, CheckpointConfig, CrossDrive, DataParallel, EpochMetrics, LrSchedule, ResumeChange,
    TrainConfig, CHECKPOINT_FORMAT,
};
pub use state::StateDir;
pub use weights::{
    load_checkpoint, load_run_weights, model_bytes, Checkpoint, BEST_WEIGHTS, LAST_WEIGHTS,
    WEIGHT_FILES,
};
