//! The weights of a run: safetensors under the release's key names, loaded into the model
//! the run's config describes.

use burn::tensor::backend::Backend;
use liploc_core::provenance::hash_bytes;
use liploc_core::{Error, Result};
use liploc_model::weights::{load_from, to_safetensors, TensorSource};
use liploc_model::{LipLoc, ModelConfig};
use std::path::Path;

use crate::CheckpointConfig;

/// The best weights of a run (by its validation criterion).
pub const BEST_WEIGHTS: &str = "model.safetensors";
/// The weights after the last completed epoch.
pub const LAST_WEIGHTS: &str = "last.safetensors";
/// The weights files of a run, as `--weights` takes them.
pub const WEIGHT_FILES: [&str; 2] = [BEST_WEIGHTS, LAST_WEIGHTS];

/// A loaded checkpoint: its config, model and the hash of its weights.
pub struct Checkpoint<B: Backend> {
    pub config: CheckpointConfig,
    pub model: LipLoc<B>,
    pub weights_hash: String,
}

/// Load `RUN_DIR/<weights>` ([`BEST_WEIGHTS`] or [`LAST_WEIGHTS`]); weights that do not fit
/// the config's model are refused with the mismatching keys.
pub fn load_checkpoint<B: Backend>(
    run_dir: &Path,
    weights: &str,
    device: &B::Device,
) -> Result<Checkpoint<B>> {
    let config = CheckpointConfig::read(run_dir)?;
    let model = LipLoc::<B>::new(&config.train.model, device);
    let (model, bytes) = load_run_weights(model, &run_dir.join(weights))?;
    Ok(Checkpoint {
        config,
        model,
        weights_hash: hash_bytes(&bytes),
    })
}

/// `model` (built from a run's config) with the run's weights file `path` loaded whole,
/// and the file's bytes; weights that do not fit are refused with the mismatching keys.
pub fn load_run_weights<B: Backend>(model: LipLoc<B>, path: &Path) -> Result<(LipLoc<B>, Vec<u8>)> {
    let bytes = liploc_io::error::read_file(path)?;
    let source = TensorSource::from_bytes(&bytes).map_err(|e| Error::invalid(path, e))?;
    let (model, report) = load_from(model, &source, "", "");
    if !report.is_complete() {
        return Err(Error::invalid(
            path,
            format!(
                "does not fit the checkpoint's config: {}",
                report.problems()
            ),
        ));
    }
    Ok((model, bytes))
}

/// The checkpoint's weights under release names, `logit_scale` included (our loader needs it;
/// `liploc-export` writes the release's exact key set for PyTorch's strict loading).
pub fn model_bytes<B: Backend>(model: &LipLoc<B>, cfg: &ModelConfig) -> Vec<u8> {
    let mut meta = std::collections::HashMap::new();
    meta.insert("format".into(), "liploc.weights".into());
    meta.insert("arch".into(), cfg.arch.clone());
    to_safetensors::<B, _>(model, &[], meta)
}
