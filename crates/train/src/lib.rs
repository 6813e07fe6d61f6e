//! liploc-train as a library: the training loop of LIP-Loc, readable top to bottom in
//! [`train`]: load data, step (both encoders, loss, backward, AdamW with the release's
//! three parameter groups), validate, checkpoint, log.
//!
//! Run directory (`liploc.checkpoint/1`): `config.json`, `model.safetensors` (best, release
//! key names), `last.safetensors`, `metrics.jsonl`, `loss.svg`, `lr.svg`, and
//! `state/epoch-NNNN/` (model, optimizer and scheduler state for `--resume`), pointed to
//! by `state/latest`. Every file is written atomically; the state directory is renamed
//! into place whole, so a kill at any moment loses at most the epoch in progress.

pub mod data;
pub mod fixtures;

use burn::module::{AutodiffModule, Module};
use burn::optim::{AdamWConfig, GradientsParams, Optimizer};
use burn::record::{FullPrecisionSettings, NamedMpkBytesRecorder, Recorder};
use burn::tensor::backend::{AutodiffBackend, Backend};
use burn::tensor::{Tensor, TensorData};
use data::{epoch_batches, prefetch, release_split, Batch, BatchSpec, FrameSet};
use liploc_core::atomic::write_atomic;
use liploc_core::plot::{line_plot_svg, Series};
use liploc_core::provenance::{hash_bytes, hash_file, InputHash};
use liploc_core::{Error, Result};
use liploc_model::transforms::InputConfig;
use liploc_model::weights::{load_from, to_safetensors, TensorSource};
use liploc_model::{loss, LipLoc, LossKind, ModelConfig, Temperature};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

pub const CHECKPOINT_FORMAT: liploc_core::format::FormatTag =
    liploc_core::format::FormatTag::new("liploc.checkpoint", 1);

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
    pub plateau_patience: usize,
    pub plateau_factor: f64,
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
            plateau_patience: 1,
            plateau_factor: 0.8,
            val_fraction: 0.2,
            val_seed: 42,
            seed: 0,
            workers: 2,
            prefetch: 4,
            cache_mb: 4096,
            max_steps_per_epoch: None,
        }
    }
}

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
}

impl Default for Plateau {
    fn default() -> Self {
        Self::new()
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

/// Everything `--resume` restores, besides the model and optimizer records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResumeState {
    pub epoch: usize,
    pub plateau: Plateau,
    pub best_metric: f64,
    pub best_epoch: usize,
    pub history: Vec<EpochMetrics>,
}

/// Where the data comes from.
pub struct TrainData {
    pub train_files: Vec<PathBuf>,
    pub val_files: Vec<PathBuf>,
}

/// Callbacks the binary uses for progress and messages (the library never prints).
pub trait Observer {
    fn epoch_start(&mut self, _epoch: usize, _steps: usize) {}
    fn step(&mut self, _loss: f64, _pairs_per_s: f64) {}
    fn epoch_end(&mut self, _m: &EpochMetrics) {}
    fn warn(&mut self, _message: &str) {}
}

pub struct Silent;
impl Observer for Silent {}

/// Initial weights for the encoders (timm checkpoints) or the whole model (a release
/// checkpoint), as safetensors.
#[derive(Debug, Clone, Default)]
pub struct InitWeights {
    pub camera: Option<PathBuf>,
    pub lidar: Option<PathBuf>,
    pub full: Option<PathBuf>,
}

fn to_tensor<B: Backend>(
    data: Vec<f32>,
    n: usize,
    size: [usize; 2],
    device: &B::Device,
) -> Tensor<B, 4> {
    Tensor::from_data(TensorData::new(data, [n, 3, size[0], size[1]]), device)
}

/// Loss of one batch under the configured loss.
pub fn batch_loss<B: Backend>(
    model: &LipLoc<B>,
    cfg: &ModelConfig,
    b: &Batch,
    device: &B::Device,
) -> (Tensor<B, 1>, Tensor<B, 2>, Tensor<B, 2>) {
    let cam = model.embed_camera(
        to_tensor(b.camera.clone(), b.n, cfg.camera_input, device),
        cfg.normalize,
    );
    let lid = model.embed_lidar(
        to_tensor(b.lidar.clone(), b.n, cfg.lidar_input, device),
        cfg.normalize,
    );
    let scale = model.logit_multiplier(&cfg.temperature);
    let l = match cfg.loss {
        LossKind::Infonce => loss::infonce(lid.clone(), cam.clone(), scale),
        LossKind::SoftClip => loss::soft_clip(lid.clone(), cam.clone(), scale),
        LossKind::Triplet => {
            let nc = model.embed_camera(
                to_tensor(
                    b.negative_camera.clone().expect("negatives"),
                    b.n,
                    cfg.camera_input,
                    device,
                ),
                cfg.normalize,
            );
            let nl = model.embed_lidar(
                to_tensor(
                    b.negative_lidar.clone().expect("negatives"),
                    b.n,
                    cfg.lidar_input,
                    device,
                ),
                cfg.normalize,
            );
            loss::triplet(lid.clone(), cam.clone(), nl, nc, cfg.triplet_margin)
        }
    };
    (l, cam, lid)
}

fn to_vec<B: Backend, const D: usize>(t: Tensor<B, D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .to_vec::<f32>()
        .expect("float data")
}

fn mean_pairwise_cosine(e: &[f32], dim: usize) -> f64 {
    let rows: Vec<Vec<f64>> = e
        .chunks_exact(dim)
        .map(|r| {
            let n = r
                .iter()
                .map(|v| (*v as f64).powi(2))
                .sum::<f64>()
                .sqrt()
                .max(1e-12);
            r.iter().map(|v| *v as f64 / n).collect()
        })
        .collect();
    let n = rows.len();
    if n < 2 {
        return 0.0;
    }
    let mut s = 0.0;
    for i in 0..n {
        for j in i + 1..n {
            s += rows[i]
                .iter()
                .zip(&rows[j])
                .map(|(a, b)| a * b)
                .sum::<f64>();
        }
    }
    s / (n * (n - 1) / 2) as f64
}

fn top1(logits_rows: &[f32], n: usize) -> f64 {
    (0..n)
        .filter(|&i| {
            let row = &logits_rows[i * n..(i + 1) * n];
            let best = (0..n).fold(0, |b, j| if row[j] > row[b] { j } else { b });
            best == i
        })
        .count() as f64
        / n as f64
}

/// Recall@1 at `threshold_m` on the ground plane (axes of the frames file), camera queries
/// against the LiDAR embeddings of the same frames.
pub fn recall_at_1(
    cam: &[f32],
    lid: &[f32],
    dim: usize,
    positions: &[Option<[f64; 3]>],
    axes: [usize; 2],
    threshold_m: f64,
) -> Option<f64> {
    let n = positions.len();
    let posed: Vec<usize> = (0..n).filter(|&i| positions[i].is_some()).collect();
    if posed.len() < 2 {
        return None;
    }
    let mut hits = 0;
    for &q in &posed {
        let qv = &cam[q * dim..(q + 1) * dim];
        let best = posed
            .iter()
            .copied()
            .max_by(|&a, &b| {
                let sa: f32 = qv
                    .iter()
                    .zip(&lid[a * dim..(a + 1) * dim])
                    .map(|(x, y)| x * y)
                    .sum();
                let sb: f32 = qv
                    .iter()
                    .zip(&lid[b * dim..(b + 1) * dim])
                    .map(|(x, y)| x * y)
                    .sum();
                sa.total_cmp(&sb).then(b.cmp(&a))
            })
            .expect("non-empty");
        let (p, r) = (
            positions[q].expect("posed"),
            positions[best].expect("posed"),
        );
        let d = ((p[axes[0]] - r[axes[0]]).powi(2) + (p[axes[1]] - r[axes[1]]).powi(2)).sqrt();
        hits += usize::from(d <= threshold_m);
    }
    Some(hits as f64 / posed.len() as f64)
}

struct Validation {
    loss: f64,
    mean_cosine_camera: f64,
    mean_cosine_lidar: f64,
    top1_l2c: f64,
    top1_c2l: f64,
    recall1: Option<f64>,
}

fn validate<B: Backend>(
    model: &LipLoc<B>,
    cfg: &TrainConfig,
    set: &Arc<FrameSet>,
    axes: [usize; 2],
    device: &B::Device,
) -> Result<Validation> {
    let m = &cfg.model;
    let spec = BatchSpec {
        camera_size: m.camera_input,
        lidar_size: m.lidar_input,
        input: cfg.input,
        augment: false,
        negatives: m.loss == LossKind::Triplet,
        seed: cfg.val_seed,
        epoch: 0,
    };
    // Fixed, unshuffled batches; the tail that does not fill a batch is embedded too.
    let order: Vec<usize> = (0..set.len()).collect();
    let bs = cfg.batch_size.min(set.len()).max(2);
    let (mut loss_sum, mut loss_n, mut t_l2c, mut t_c2l) = (0.0, 0usize, 0.0, 0.0);
    let (mut cams, mut lids, mut positions) = (Vec::new(), Vec::new(), Vec::new());
    for chunk in order.chunks(bs) {
        let b = data::make_batch(set, chunk, &spec, 0)?;
        let (l, cam, lid) = batch_loss(model, m, &b, device);
        let (cam, lid) = (to_vec(cam), to_vec(lid));
        if chunk.len() == bs {
            loss_sum += to_vec(l)[0] as f64;
            loss_n += 1;
            let dim = m.projection_dim;
            let sim = |a: &[f32], b: &[f32]| -> Vec<f32> {
                let n = chunk.len();
                let mut out = vec![0.0; n * n];
                for i in 0..n {
                    for j in 0..n {
                        out[i * n + j] = a[i * dim..(i + 1) * dim]
                            .iter()
                            .zip(&b[j * dim..(j + 1) * dim])
                            .map(|(x, y)| x * y)
                            .sum();
                    }
                }
                out
            };
            t_l2c += top1(&sim(&lid, &cam), chunk.len());
            t_c2l += top1(&sim(&cam, &lid), chunk.len());
        }
        cams.extend(cam);
        lids.extend(lid);
        positions.extend(b.positions);
    }
    let dim = m.projection_dim;
    let nb = loss_n.max(1) as f64;
    Ok(Validation {
        loss: loss_sum / nb,
        mean_cosine_camera: mean_pairwise_cosine(&cams, dim),
        mean_cosine_lidar: mean_pairwise_cosine(&lids, dim),
        top1_l2c: t_l2c / nb,
        top1_c2l: t_c2l / nb,
        recall1: recall_at_1(&cams, &lids, dim, &positions, axes, 20.0),
    })
}

/// One optimisation step: forward both encoders, loss, backward, AdamW per group
/// (camera encoder, LiDAR encoder, heads). Returns the updated model and the loss.
pub fn step<B: AutodiffBackend>(
    model: LipLoc<B>,
    opt: &mut Optimizers<B>,
    cfg: &ModelConfig,
    batch: &Batch,
    lrs: [f64; 3],
    device: &B::Device,
) -> (LipLoc<B>, f64) {
    let (l, _, _) = batch_loss(&model, cfg, batch, device);
    let value = to_vec(l.clone())[0] as f64;
    let mut grads = l.backward();
    let g_camera = GradientsParams::from_module(&mut grads, &model.encoder_camera);
    let g_lidar = GradientsParams::from_module(&mut grads, &model.encoder_lidar);
    let g_heads = GradientsParams::from_grads(grads, &model);
    let model = opt.camera.step(lrs[0], model, g_camera);
    let model = opt.lidar.step(lrs[1], model, g_lidar);
    let model = opt.heads.step(lrs[2], model, g_heads);
    (model, value)
}

type Adam<B> = burn::optim::adaptor::OptimizerAdaptor<burn::optim::AdamW, LipLoc<B>, B>;

pub struct Optimizers<B: AutodiffBackend> {
    camera: Adam<B>,
    lidar: Adam<B>,
    heads: Adam<B>,
}

pub fn optimizers<B: AutodiffBackend>(cfg: &TrainConfig) -> Optimizers<B> {
    // PyTorch AdamW defaults (eps 1e-8); weight decay only on the heads, as the release.
    let base = || {
        AdamWConfig::new()
            .with_epsilon(1e-8)
            .with_beta_1(0.9)
            .with_beta_2(0.999)
    };
    Optimizers {
        camera: base().with_weight_decay(0.0).init(),
        lidar: base().with_weight_decay(0.0).init(),
        heads: base()
            .with_weight_decay(cfg.weight_decay_head as f32)
            .init(),
    }
}

fn recorder() -> NamedMpkBytesRecorder<FullPrecisionSettings> {
    NamedMpkBytesRecorder::<FullPrecisionSettings>::default()
}

fn rec_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::invalid(path, format!("cannot read training state: {e}"))
}

/// The preprocessing parameters shared by all `files` (refuses a mix).
pub fn common_preprocessing(files: &[PathBuf]) -> Result<(serde_json::Value, [usize; 2])> {
    let mut first: Option<(PathBuf, serde_json::Value, [usize; 2])> = None;
    for f in files {
        let r = liploc_core::frames::FramesReader::open(f)?;
        let p = r.meta().preprocessing.clone();
        match &first {
            None => first = Some((f.clone(), p, r.meta().ground_axes)),
            Some((f0, p0, _)) if *p0 != p => {
                let differs = differing_key(p0, &p).unwrap_or_else(|| "?".into());
                return Err(Error::Usage(format!(
                    "{} and {} were preprocessed differently ({differs}: {} vs {}); preprocess them alike",
                    f0.display(), f.display(), lookup(p0, &differs), lookup(&p, &differs)
                )));
            }
            _ => {}
        }
    }
    let (_, p, axes) = first.ok_or_else(|| Error::Usage("no frames files given".into()))?;
    Ok((p, axes))
}

fn lookup(v: &serde_json::Value, dotted: &str) -> String {
    dotted.split('.').fold(v, |v, k| &v[k]).to_string()
}

/// First key path (dotted) where two JSON values differ.
pub fn differing_key(a: &serde_json::Value, b: &serde_json::Value) -> Option<String> {
    match (a, b) {
        (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            for k in keys {
                match (x.get(k), y.get(k)) {
                    (Some(va), Some(vb)) if va == vb => {}
                    (Some(va), Some(vb)) => {
                        return Some(match differing_key(va, vb) {
                            Some(sub) => format!("{k}.{sub}"),
                            None => k.clone(),
                        })
                    }
                    _ => return Some(k.clone()),
                }
            }
            None
        }
        _ if a != b => None,
        _ => None,
    }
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
}

impl CheckpointConfig {
    pub fn read(run_dir: &Path) -> Result<Self> {
        let path = run_dir.join("config.json");
        let text = liploc_core::error::read_text(&path)?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::invalid(&path, format!("not JSON: {e}")))?;
        let found = v["format"].as_str().unwrap_or("none");
        let (name, version) = found.split_once('/').unwrap_or((found, "?"));
        CHECKPOINT_FORMAT.check(&path, name, version)?;
        serde_json::from_value(v)
            .map_err(|e| Error::invalid(&path, format!("bad checkpoint config: {e}")))
    }
}

/// A loaded checkpoint: its config, model and the hash of its weights.
pub struct Checkpoint<B: Backend> {
    pub config: CheckpointConfig,
    pub model: LipLoc<B>,
    pub weights_hash: String,
}

/// Load `RUN_DIR/<weights>` (`model.safetensors` = best, `last.safetensors`).
pub fn load_checkpoint<B: Backend>(
    run_dir: &Path,
    weights: &str,
    device: &B::Device,
) -> Result<Checkpoint<B>> {
    let config = CheckpointConfig::read(run_dir)?;
    let path = run_dir.join(weights);
    let bytes = liploc_core::error::read_file(&path)?;
    let source = TensorSource::from_bytes(&bytes).map_err(|e| Error::invalid(&path, e))?;
    let (model, report) = load_from(
        LipLoc::<B>::new(&config.train.model, device),
        &source,
        "",
        "",
    );
    if !report.is_complete() {
        return Err(Error::invalid(
            &path,
            format!(
                "does not fit the checkpoint's config: {}",
                report.problems()
            ),
        ));
    }
    Ok(Checkpoint {
        config,
        model,
        weights_hash: hash_bytes(&bytes),
    })
}

fn load_init<B: Backend>(model: LipLoc<B>, init: &InitWeights) -> Result<LipLoc<B>> {
    let mut model = model;
    for (file, module_prefix) in [
        (&init.full, ""),
        (&init.camera, "encoder_camera.model."),
        (&init.lidar, "encoder_lidar.model."),
    ] {
        let Some(file) = file else { continue };
        let bytes = liploc_core::error::read_file(file)?;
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

/// The checkpoint's weights under release names, `logit_scale` included (our loader needs it;
/// `liploc-export` writes the release's exact key set for PyTorch's strict loading).
pub fn model_bytes<B: Backend>(model: &LipLoc<B>, cfg: &ModelConfig) -> Vec<u8> {
    let mut meta = std::collections::HashMap::new();
    meta.insert("format".into(), "liploc.weights".into());
    meta.insert("arch".into(), cfg.arch.clone());
    to_safetensors::<B, _>(model, &[], meta)
}

/// The training loop. `resume`: continue the run in `out` from its last completed epoch.
pub fn train<B: AutodiffBackend>(
    cfg: &TrainConfig,
    data: &TrainData,
    out: &Path,
    init: &InitWeights,
    resume: bool,
    device: &B::Device,
    obs: &mut dyn Observer,
) -> Result<Vec<EpochMetrics>> {
    cfg.model.validate().map_err(Error::Usage)?;
    let all_files: Vec<PathBuf> = data
        .train_files
        .iter()
        .chain(&data.val_files)
        .cloned()
        .collect();
    let (preprocessing, axes) = common_preprocessing(&all_files)?;

    // ---- data ----
    let set = FrameSet::open(&data.train_files, cfg.cache_mb)?;
    for f in &set.readers {
        if f.len() < 2 {
            return Err(Error::invalid(
                f.path(),
                format!("holds {} frame(s); training needs at least 2", f.len()),
            ));
        }
    }
    let (train_set, val_set) = if data.val_files.is_empty() {
        let (tr, va) = release_split(set.len(), cfg.val_fraction, cfg.val_seed);
        let val = FrameSet::open(&data.train_files, cfg.cache_mb)?.subset(&va);
        (set.subset(&tr), val)
    } else {
        (set, FrameSet::open(&data.val_files, cfg.cache_mb)?)
    };
    if cfg.batch_size < 2 || cfg.batch_size > train_set.len() {
        return Err(Error::Usage(format!(
            "batch size {} does not fit the training set of {} frames (need 2 <= batch <= frames)",
            cfg.batch_size,
            train_set.len()
        )));
    }
    if val_set.len() < 2 {
        return Err(Error::Usage(format!(
            "the validation set has {} frame(s); need at least 2",
            val_set.len()
        )));
    }
    let (train_set, val_set) = (Arc::new(train_set), Arc::new(val_set));

    // ---- model, optimizers, state ----
    let mut inputs = Vec::new();
    for f in &all_files {
        inputs.push(InputHash {
            path: f.display().to_string(),
            blake3: hash_file(f)?,
        });
    }
    B::seed(device, cfg.seed);
    let mut model: LipLoc<B> = LipLoc::new(&cfg.model, device);
    if let Temperature::Fixed { .. } = cfg.model.temperature {
        model.logit_scale = model.logit_scale.set_require_grad(false);
    }
    let mut opt = optimizers::<B>(cfg);
    let mut state = ResumeState {
        epoch: 0,
        plateau: Plateau::new(),
        best_metric: f64::INFINITY,
        best_epoch: 0,
        history: Vec::new(),
    };
    if resume {
        let previous = CheckpointConfig::read(out)?;
        // Only the number of epochs may change when resuming.
        if (TrainConfig {
            epochs: cfg.epochs,
            ..previous.train.clone()
        }) != *cfg
        {
            let a = serde_json::to_value(&previous.train).expect("serialises");
            let b = serde_json::to_value(cfg).expect("serialises");
            return Err(Error::Usage(format!(
                "{} was trained with another configuration ({} differs); resume with the same settings",
                out.display(),
                differing_key(&a, &b).unwrap_or_else(|| "?".into())
            )));
        }
        let latest = liploc_core::error::read_text(&out.join("state/latest"))?;
        let dir = out.join("state").join(latest.trim());
        let read = |name: &str| liploc_core::error::read_file(&dir.join(name));
        let rec = recorder();
        model = model.load_record(
            Recorder::<B>::load(&rec, read("model.mpk")?, device).map_err(|e| rec_err(&dir, e))?,
        );
        opt.camera = opt.camera.load_record(
            Recorder::<B>::load(&rec, read("opt_camera.mpk")?, device)
                .map_err(|e| rec_err(&dir, e))?,
        );
        opt.lidar = opt.lidar.load_record(
            Recorder::<B>::load(&rec, read("opt_lidar.mpk")?, device)
                .map_err(|e| rec_err(&dir, e))?,
        );
        opt.heads = opt.heads.load_record(
            Recorder::<B>::load(&rec, read("opt_heads.mpk")?, device)
                .map_err(|e| rec_err(&dir, e))?,
        );
        state = serde_json::from_slice(&read("state.json")?).map_err(|e| rec_err(&dir, e))?;
    } else {
        model = load_init(model, init)?;
        std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    }
    let best_name = if val_set
        .samples
        .iter()
        .filter(|s| s.position.is_some())
        .count()
        >= 2
        && !data.val_files.is_empty()
    {
        "val_recall1_2d3d"
    } else {
        "val_loss"
    };

    // ---- epochs ----
    for epoch in state.epoch..cfg.epochs {
        let started = Instant::now();
        // Dropout and every other random draw of this epoch depend on (seed, epoch) only,
        // so a resumed run repeats an uninterrupted one.
        B::seed(
            device,
            liploc_core::rng::hash(&[cfg.seed, epoch as u64, 0xe90c]),
        );
        let mut batches = epoch_batches(train_set.len(), cfg.batch_size, cfg.seed, epoch);
        if let Some(max) = cfg.max_steps_per_epoch {
            batches.truncate(max);
        }
        let spec = BatchSpec {
            camera_size: cfg.model.camera_input,
            lidar_size: cfg.model.lidar_input,
            input: cfg.input,
            augment: true,
            negatives: cfg.model.loss == LossKind::Triplet,
            seed: cfg.seed,
            epoch,
        };
        obs.epoch_start(epoch, batches.len());
        let lrs = [cfg.lr_camera, cfg.lr_lidar, cfg.lr_head].map(|lr| lr * state.plateau.scale);
        let (mut loss_sum, mut steps, mut pairs) = (0.0, 0usize, 0usize);
        for batch in prefetch(train_set.clone(), batches, spec, cfg.workers, cfg.prefetch) {
            let batch = batch?;
            let (m, value) = step(model, &mut opt, &cfg.model, &batch, lrs, device);
            model = m;
            if !value.is_finite() {
                return Err(Error::Usage(format!(
                    "loss became {value} at epoch {epoch} step {steps}; lower the learning rates"
                )));
            }
            loss_sum += value;
            steps += 1;
            pairs += batch.n;
            obs.step(value, pairs as f64 / started.elapsed().as_secs_f64());
        }
        let train_secs = started.elapsed().as_secs_f64();
        let valid = model.valid();
        let v = validate(&valid, cfg, &val_set, axes, device)?;
        state
            .plateau
            .step(v.loss, cfg.plateau_patience, cfg.plateau_factor);
        let collapsed = v.mean_cosine_camera > 0.95 || v.mean_cosine_lidar > 0.95;
        let metrics = EpochMetrics {
            epoch,
            train_loss: loss_sum / steps.max(1) as f64,
            val_loss: v.loss,
            lr_camera: lrs[0],
            lr_lidar: lrs[1],
            lr_head: lrs[2],
            logit_scale: to_vec(valid.logit_multiplier(&cfg.model.temperature))[0] as f64,
            mean_cosine_camera: v.mean_cosine_camera,
            mean_cosine_lidar: v.mean_cosine_lidar,
            top1_lidar_to_camera: v.top1_l2c,
            top1_camera_to_lidar: v.top1_c2l,
            val_recall1_2d3d: v.recall1,
            pairs_per_s: pairs as f64 / train_secs,
            seconds: started.elapsed().as_secs_f64(),
            collapsed,
        };
        if collapsed {
            let hint = if cfg.model.normalize {
                "early epochs often look like this; if it persists, lower the learning rates or add data"
            } else {
                "the release recipe (unnormalised, temperature 1) does this on small data: try --recipe liploc"
            };
            obs.warn(&format!(
                "epoch {epoch}: embeddings look collapsed (mean pairwise cosine camera {:.3}, lidar {:.3}); {hint}",
                v.mean_cosine_camera, v.mean_cosine_lidar
            ));
        }
        // Lower is better for both criteria (recall enters negated).
        let score = if best_name == "val_recall1_2d3d" {
            -v.recall1.unwrap_or(0.0)
        } else {
            v.loss
        };
        let bytes = model_bytes(&valid, &cfg.model);
        write_atomic(&out.join("last.safetensors"), &bytes)?;
        // Also when no best weights exist yet (a first epoch whose metric is not finite).
        if score < state.best_metric || !out.join("model.safetensors").is_file() {
            state.best_metric = score;
            state.best_epoch = epoch;
            write_atomic(&out.join("model.safetensors"), &bytes)?;
        }
        state.epoch = epoch + 1;
        state.history.push(metrics.clone());
        save_state(out, &model, &opt, &state)?;
        write_logs(out, &state.history)?;
        let best_bytes = liploc_core::error::read_file(&out.join("model.safetensors"))?;
        let config = CheckpointConfig {
            format: CHECKPOINT_FORMAT.to_string(),
            tool_version: env!("CARGO_PKG_VERSION").into(),
            train: cfg.clone(),
            preprocessing: preprocessing.clone(),
            ground_axes: axes,
            inputs: inputs.clone(),
            train_files: data.train_files.clone(),
            val_files: data.val_files.clone(),
            epoch: state.epoch,
            best_metric: if best_name == "val_recall1_2d3d" {
                -state.best_metric
            } else {
                state.best_metric
            },
            best_metric_name: best_name.into(),
            best_epoch: state.best_epoch,
            model_blake3: hash_bytes(&best_bytes),
        };
        write_atomic(
            &out.join("config.json"),
            serde_json::to_string_pretty(&config)
                .expect("serialises")
                .as_bytes(),
        )?;
        obs.epoch_end(&metrics);
    }
    Ok(state.history)
}

fn save_state<B: AutodiffBackend>(
    out: &Path,
    model: &LipLoc<B>,
    opt: &Optimizers<B>,
    state: &ResumeState,
) -> Result<()> {
    let name = format!("epoch-{:04}", state.epoch);
    let state_dir = out.join("state");
    let tmp = state_dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let rec = recorder();
    let enc = |e: burn::record::RecorderError| {
        Error::invalid(&tmp, format!("cannot record training state: {e}"))
    };
    write_atomic(
        &tmp.join("model.mpk"),
        &Recorder::<B>::record(&rec, model.clone().into_record(), ()).map_err(enc)?,
    )?;
    write_atomic(
        &tmp.join("opt_camera.mpk"),
        &Recorder::<B>::record(&rec, opt.camera.to_record(), ()).map_err(enc)?,
    )?;
    write_atomic(
        &tmp.join("opt_lidar.mpk"),
        &Recorder::<B>::record(&rec, opt.lidar.to_record(), ()).map_err(enc)?,
    )?;
    write_atomic(
        &tmp.join("opt_heads.mpk"),
        &Recorder::<B>::record(&rec, opt.heads.to_record(), ()).map_err(enc)?,
    )?;
    write_atomic(
        &tmp.join("state.json"),
        serde_json::to_string_pretty(state)
            .expect("serialises")
            .as_bytes(),
    )?;
    let final_dir = state_dir.join(&name);
    let _ = std::fs::remove_dir_all(&final_dir);
    std::fs::rename(&tmp, &final_dir).map_err(|e| Error::io(&final_dir, e))?;
    write_atomic(&state_dir.join("latest"), name.as_bytes())?;
    // Older states are no longer needed.
    if let Ok(entries) = std::fs::read_dir(&state_dir) {
        for e in entries.flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            if n.starts_with("epoch-") && n != name {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
    Ok(())
}

fn write_logs(out: &Path, history: &[EpochMetrics]) -> Result<()> {
    let lines: String = history
        .iter()
        .map(|m| serde_json::to_string(m).expect("serialises") + "\n")
        .collect();
    write_atomic(&out.join("metrics.jsonl"), lines.as_bytes())?;
    let pts = |f: &dyn Fn(&EpochMetrics) -> f64| {
        history
            .iter()
            .map(|m| (m.epoch as f64, f(m)))
            .collect::<Vec<_>>()
    };
    let loss = line_plot_svg(
        "loss",
        "epoch",
        "loss",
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
        "lr",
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
