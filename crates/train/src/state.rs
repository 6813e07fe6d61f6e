//! Where a run's model and optimisers come from and go: initial weights (timm or release
//! checkpoints), and the resumable state saved after every epoch into the checkpoint's
//! state directory ([`liploc_checkpoint::StateDir`]).

use burn::module::Module;
use burn::optim::Optimizer;
use burn::record::{FullPrecisionSettings, NamedMpkBytesRecorder, Recorder, RecorderError};
use burn::tensor::backend::{AutodiffBackend, Backend};
use liploc_checkpoint::{EpochMetrics, StateDir};
use liploc_core::{Error, Result};
use liploc_model::weights::{load_from, TensorSource};
use liploc_model::LipLoc;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

use crate::average::WeightAverage;
use crate::schedule::{Optimizers, Plateau};

/// Everything `--resume` restores besides the model and optimiser records (`state.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResumeState {
    pub epoch: usize,
    pub plateau: Plateau,
    pub best_metric: f64,
    pub best_epoch: usize,
    pub history: Vec<EpochMetrics>,
    /// Epochs in the weight average (`average.safetensors` of the state; 0 = none).
    #[serde(default)]
    pub averaged_epochs: usize,
}

impl ResumeState {
    pub fn new() -> Self {
        ResumeState {
            epoch: 0,
            plateau: Plateau::new(),
            best_metric: f64::INFINITY,
            best_epoch: 0,
            history: Vec::new(),
            averaged_epochs: 0,
        }
    }
}

impl Default for ResumeState {
    fn default() -> Self {
        Self::new()
    }
}

/// Initial weights for the encoders (timm checkpoints) or the whole model (a release
/// checkpoint), as `.safetensors` or `.pth`; or a trained run to go on from.
#[derive(Debug, Clone, Default)]
pub struct InitWeights {
    pub camera: Option<PathBuf>,
    pub lidar: Option<PathBuf>,
    pub full: Option<PathBuf>,
    /// A trained run directory whose best weights (`model.safetensors`) are the start:
    /// every weight, the learnt temperature and the BatchNorm statistics included.
    pub run: Option<PathBuf>,
}

/// `model` with the initial weights loaded; weights that do not fit are refused.
pub fn load_init<B: Backend>(model: LipLoc<B>, init: &InitWeights) -> Result<LipLoc<B>> {
    let mut model = model;
    if let Some(run) = &init.run {
        let best = run.join(liploc_checkpoint::BEST_WEIGHTS);
        model = liploc_checkpoint::load_run_weights(model, &best)?.0;
    }
    for (file, module_prefix) in [
        (&init.full, ""),
        (&init.camera, "encoder_camera.model."),
        (&init.lidar, "encoder_lidar.model."),
    ] {
        let Some(file) = file else { continue };
        let bytes = liploc_io::error::read_file(file)?;
        let source = TensorSource::from_bytes(&bytes).map_err(|e| Error::invalid(file, e))?;
        let (m, report) = load_from(model, &source, module_prefix, "");
        // A release checkpoint has no logit_scale: it keeps its initial value.
        let fits = if module_prefix.is_empty() {
            report.fits_release()
        } else {
            report.is_complete()
        };
        if !fits {
            return Err(Error::invalid(
                file,
                format!("does not fit the model: {}", report.problems()),
            ));
        }
        model = m;
    }
    Ok(model)
}

fn recorder() -> NamedMpkBytesRecorder<FullPrecisionSettings> {
    NamedMpkBytesRecorder::<FullPrecisionSettings>::default()
}

const MODEL: &str = "model.mpk";
const OPTIMIZERS: [&str; 3] = ["opt_camera.mpk", "opt_lidar.mpk", "opt_heads.mpk"];
const STATE: &str = "state.json";
/// The weight average's running mean (with `state.averaged_epochs` > 0).
pub const AVERAGE: &str = "average.safetensors";

/// Save the model, optimisers, `state` and the weight average (as weights, when there is
/// one) as the run's newest state directory.
pub fn save_state<B: AutodiffBackend>(
    out: &Path,
    model: &LipLoc<B>,
    opt: &Optimizers<B>,
    state: &ResumeState,
    average: Option<Vec<u8>>,
) -> Result<()> {
    let rec = recorder();
    let enc = |e: RecorderError| {
        Error::invalid(
            out.join("state"),
            format!("cannot record training state: {e}"),
        )
    };
    let mut files = vec![
        (
            MODEL,
            Recorder::<B>::record(&rec, model.clone().into_record(), ()).map_err(enc)?,
        ),
        (
            OPTIMIZERS[0],
            Recorder::<B>::record(&rec, opt.camera.to_record(), ()).map_err(enc)?,
        ),
        (
            OPTIMIZERS[1],
            Recorder::<B>::record(&rec, opt.lidar.to_record(), ()).map_err(enc)?,
        ),
        (
            OPTIMIZERS[2],
            Recorder::<B>::record(&rec, opt.heads.to_record(), ()).map_err(enc)?,
        ),
        (
            STATE,
            serde_json::to_vec_pretty(state).expect("the state serialises"),
        ),
    ];
    files.extend(average.map(|bytes| (AVERAGE, bytes)));
    StateDir::write(out, state.epoch, &files)?;
    Ok(())
}

/// Restore the model, optimisers, state and weight average of the run in `out` from its
/// newest state.
pub fn load_state<B: AutodiffBackend>(
    out: &Path,
    model: LipLoc<B>,
    opt: Optimizers<B>,
    device: &B::Device,
) -> Result<(LipLoc<B>, Optimizers<B>, ResumeState, WeightAverage)> {
    let dir = StateDir::latest(out)?;
    let rec = recorder();
    let bad =
        |e: RecorderError| Error::invalid(&dir.dir, format!("cannot read training state: {e}"));
    let load = |name: &str| -> Result<_> { dir.read(name) };
    let model = model.load_record(Recorder::<B>::load(&rec, load(MODEL)?, device).map_err(bad)?);
    let Optimizers {
        camera,
        lidar,
        heads,
    } = opt;
    let opt = Optimizers {
        camera: camera
            .load_record(Recorder::<B>::load(&rec, load(OPTIMIZERS[0])?, device).map_err(bad)?),
        lidar: lidar
            .load_record(Recorder::<B>::load(&rec, load(OPTIMIZERS[1])?, device).map_err(bad)?),
        heads: heads
            .load_record(Recorder::<B>::load(&rec, load(OPTIMIZERS[2])?, device).map_err(bad)?),
    };
    let state: ResumeState = serde_json::from_slice(&load(STATE)?).map_err(|e| {
        Error::invalid(
            dir.dir.join(STATE),
            format!("cannot read training state: {e}"),
        )
    })?;
    let average = match state.averaged_epochs {
        0 => WeightAverage::default(),
        n => WeightAverage::from_weights(n, &load(AVERAGE)?)
            .map_err(|e| Error::invalid(dir.dir.join(AVERAGE), e))?,
    };
    Ok((model, opt, state, average))
}
