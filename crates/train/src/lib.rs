//! liploc-train as a library: the training loop of LIP-Loc, [`train`], reading top to
//! bottom as the loop it is. Each job has its module:
//!
//! - [`config`]: the data files and the checks made before anything is written;
//! - [`data`]: frames files -> batches, built on worker threads;
//! - [`step`]: one optimisation step (both encoders, loss, backward, AdamW per group);
//! - [`schedule`]: the three AdamW groups and the plateau schedule;
//! - [`validate`]: validation metrics after each epoch;
//! - [`average`]: the weight average of the last epochs (`--average-from`);
//! - [`state`]: initial weights, and the resumable state saved after each epoch;
//! - [`logs`]: progress callbacks, `metrics.jsonl` and plots;
//! - [`parallel`]: data-parallel replicas on burn's collective operations.
//!
//! The run directory it writes is `liploc.checkpoint/1`, defined in
//! [`liploc_checkpoint`].

pub mod average;
/// The data loader, its own crate: frames files -> batches on worker threads.
pub use liploc_batches as data;
pub mod config;
pub mod logs;
pub mod parallel;
pub mod schedule;
pub mod state;
pub mod step;
pub mod validate;

pub use config::{Start, TrainData};
pub use liploc_checkpoint::{EpochMetrics, TrainConfig};
pub use logs::{Observer, Silent};
pub use parallel::{Layout, Nodes, Peer};
pub use schedule::{optimizers, Optimizers, Plateau};
pub use state::{InitWeights, ResumeState};
pub use step::step;

use burn::module::{AutodiffModule, Module};
use burn::tensor::backend::AutodiffBackend;
use liploc_checkpoint::{
    model_bytes, BaseRun, CheckpointConfig, DataParallel, BEST_WEIGHTS, CHECKPOINT_FORMAT,
    LAST_WEIGHTS,
};
use liploc_core::provenance::{hash_bytes, hash_file, InputHash};
use liploc_core::{Error, Result};
use liploc_io::atomic::write_atomic;
use liploc_model::{LipLoc, LossKind, Temperature};
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use data::{
    epoch_batches, epoch_batches_by_drive, prefetch, release_split, BatchSpec, FrameSet, Shard,
};
use validate::{validate, Validation};

/// The training loop, writing the run directory `out` (see [`Start`] for what may already
/// be there).
pub fn train<B: AutodiffBackend>(
    cfg: &TrainConfig,
    data: &TrainData,
    out: &Path,
    init: &InitWeights,
    start: Start,
    device: &B::Device,
    obs: &mut dyn Observer,
) -> Result<Vec<EpochMetrics>> {
    let devices = std::slice::from_ref(device);
    train_parallel::<B>(cfg, data, out, init, start, devices, &Layout::single(), obs)
}

/// [`train`] with one replica on each of `devices` (threads of this process) and, with
/// `layout.nodes`, on every node's devices alike (see [`parallel`]). Rank 0 (this
/// process's first device on node 0) validates and writes the run directory; the
/// replicas of other nodes read it only to resume. Returns rank 0's metrics (none on
/// other nodes).
#[allow(clippy::too_many_arguments)]
pub fn train_parallel<B: AutodiffBackend>(
    cfg: &TrainConfig,
    data: &TrainData,
    out: &Path,
    init: &InitWeights,
    start: Start,
    devices: &[B::Device],
    layout: &Layout,
    obs: &mut dyn Observer,
) -> Result<Vec<EpochMetrics>> {
    cfg.check().map_err(Error::Usage)?;
    layout.check()?;
    if devices.len() != layout.local {
        return Err(Error::Usage(format!(
            "{} device(s) given for a layout of {} per node",
            devices.len(),
            layout.local
        )));
    }
    let world = layout.world();
    if !cfg.batch_size.is_multiple_of(world) {
        return Err(Error::Usage(format!(
            "batch size {} does not divide among {world} replicas; use a multiple of {world}",
            cfg.batch_size
        )));
    }
    let writes = layout.node_rank() == 0;
    // One writer per run directory; a lock left by a killed run is taken over.
    let lock = match writes {
        true => Some(liploc_io::lock::OutputLock::acquire(out, "liploc-train")?),
        false => None,
    };
    if let Some(warning) = lock.as_ref().and_then(|w| w.takeover_warning()) {
        obs.warn(&warning);
    }
    if writes {
        config::prepare_out(out, start)?;
    }
    if start == Start::Resume {
        config::check_resumable(out, cfg)?;
    }
    let run = Run::open(cfg, data, out, layout, (init, start), obs)?;
    let begun = begin::<B>(cfg, out, init, start, &devices[0], writes)?;
    // This process's other devices (none on one device) each run a replica on a thread of
    // its own; the first device's runs here. One device is a world of one replica.
    std::thread::scope(|scope| {
        let followers: Vec<_> = devices
            .iter()
            .enumerate()
            .skip(1)
            .map(|(k, device)| {
                let replica = begun.replica(device);
                let run = &run;
                scope.spawn(move || {
                    let peer = Peer::join::<B>(layout, k, device)?;
                    epochs(run, replica, &peer, device, &mut Silent)
                })
            })
            .collect();
        let peer = Peer::join::<B>(layout, 0, &devices[0])?;
        let done = epochs(&run, begun, &peer, &devices[0], obs);
        drop(peer);
        let others = followers
            .into_iter()
            .map(|f| f.join().expect("a replica's thread panicked"));
        others.fold(done, |first, other| first.and_then(|d| other.map(|_| d)))
    })
}

/// What every replica of a run reads and none changes: the settings, the frame sets and
/// the provenance the writer records.
struct Run<'a> {
    cfg: &'a TrainConfig,
    data: &'a TrainData,
    out: &'a Path,
    layout: &'a Layout,
    preprocessing: serde_json::Value,
    axes: [usize; 2],
    train_set: Arc<FrameSet>,
    val_set: Arc<FrameSet>,
    inputs: Vec<InputHash>,
    best: Criterion,
    base_run: Option<BaseRun>,
}

impl<'a> Run<'a> {
    fn open(
        cfg: &'a TrainConfig,
        data: &'a TrainData,
        out: &'a Path,
        layout: &'a Layout,
        (init, start): (&InitWeights, Start),
        obs: &mut dyn Observer,
    ) -> Result<Self> {
        let (preprocessing, axes) = config::common_preprocessing(&data.all_files())?;
        let base_run = config::base_run(init.run.as_deref(), out, start, &preprocessing)?;
        let (train_set, val_set) = open_sets(cfg, data, obs)?;
        let inputs = data
            .all_files()
            .iter()
            .map(|f| {
                Ok(InputHash {
                    path: f.display().to_string(),
                    blake3: hash_file(f)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let best = Criterion::for_run(&val_set, data);
        Ok(Run {
            cfg,
            data,
            out,
            layout,
            preprocessing,
            axes,
            train_set,
            val_set,
            inputs,
            best,
            base_run,
        })
    }
}

/// The algorithm, as one replica runs it from its state on, in step with the others:
/// per epoch, one pass over the training batches, then (rank 0) validation and the
/// epoch's files, whose outcome the other replicas follow.
fn epochs<B: AutodiffBackend>(
    run: &Run,
    begun: Begun<B>,
    peer: &Peer,
    device: &B::Device,
    obs: &mut dyn Observer,
) -> Result<Vec<EpochMetrics>> {
    let Begun {
        model,
        mut opt,
        mut state,
        mut average,
    } = begun;
    let mut model = peer.same_weights(model)?;
    let (cfg, out) = (run.cfg, run.out);
    for epoch in state.epoch..cfg.epochs {
        if stop_agreed::<B>(peer, obs, device)? {
            return Err(stopped(out, epoch));
        }
        let started = Instant::now();
        let lrs = schedule::learning_rates(&state.plateau, cfg, epoch);
        let Some((m, train_loss, pairs)) = train_epoch(
            model,
            &mut opt,
            cfg,
            &run.train_set,
            epoch,
            lrs,
            device,
            peer,
            obs,
        )?
        else {
            return Err(stopped(out, epoch));
        };
        model = m;
        let train = EpochTrained {
            epoch,
            train_loss,
            lrs,
            pairs_per_s: pairs as f64 / started.elapsed().as_secs_f64(),
            started,
        };
        if peer.rank == 0 {
            let done = end_epoch(
                run,
                &model,
                &opt,
                &mut state,
                &mut average,
                train,
                device,
                obs,
            );
            // The others' plateau step is rank 0's, and they stop when it could not save.
            let val_loss = done.as_ref().map_or(0.0, |m| m.val_loss as f32);
            peer.agree::<B>(&[val_loss, done.is_err() as u8 as f32], device)?;
            obs.epoch_end(&done?);
        } else {
            follow_epoch_end::<B>(peer, cfg, &mut state, epoch, device)?;
        }
    }
    Ok(state.history)
}

/// Whether any replica was asked to stop (rank 0's observer holds the signal handler).
fn stop_agreed<B: AutodiffBackend>(
    peer: &Peer,
    obs: &mut dyn Observer,
    device: &B::Device,
) -> Result<bool> {
    Ok(peer.agree::<B>(&[obs.should_stop() as u8 as f32], device)?[0] > 0.0)
}

/// A replica other than rank 0 at the end of `epoch`: takes rank 0's validation loss (its
/// plateau step), and stops when rank 0 could not write the epoch.
fn follow_epoch_end<B: AutodiffBackend>(
    peer: &Peer,
    cfg: &TrainConfig,
    state: &mut ResumeState,
    epoch: usize,
    device: &B::Device,
) -> Result<()> {
    let [val_loss, failed] = peer.agree::<B>(&[0.0, 0.0], device)?[..] else {
        unreachable!("two values agreed")
    };
    if failed > 0.0 {
        return Err(Error::Failed(format!(
            "data-parallel replica {}: rank 0 could not finish epoch {epoch} (its error says why)",
            peer.rank
        )));
    }
    let (patience, factor) = (cfg.plateau_patience, cfg.plateau_factor);
    state.plateau.step(val_loss as f64, patience, factor);
    state.epoch = epoch + 1;
    Ok(())
}

/// An epoch's training figures, for its metrics.
struct EpochTrained {
    epoch: usize,
    train_loss: f64,
    lrs: [f64; 3],
    pairs_per_s: f64,
    started: Instant,
}

/// Rank 0's end of an epoch: validation, the plateau's step, then the epoch's files.
#[allow(clippy::too_many_arguments)]
fn end_epoch<B: AutodiffBackend>(
    run: &Run,
    model: &LipLoc<B>,
    opt: &Optimizers<B>,
    state: &mut ResumeState,
    average: &mut average::WeightAverage,
    t: EpochTrained,
    device: &B::Device,
    obs: &mut dyn Observer,
) -> Result<EpochMetrics> {
    let (cfg, data, out, axes, best) = (run.cfg, run.data, run.out, run.axes, &run.best);
    let (epoch, lrs) = (t.epoch, t.lrs);
    let valid = model.valid();
    let v = validate(&valid, cfg, &run.val_set, axes, device)?;
    state
        .plateau
        .step(v.loss, cfg.plateau_patience, cfg.plateau_factor);
    if v.collapsed() {
        obs.warn(&logs::collapse_warning(
            epoch,
            [v.mean_cosine_camera, v.mean_cosine_lidar],
            cfg.model.normalize,
        ));
    }
    let metrics = EpochMetrics {
        epoch,
        train_loss: t.train_loss,
        val_loss: v.loss,
        lr_camera: lrs[0],
        lr_lidar: lrs[1],
        lr_head: lrs[2],
        logit_scale: step::to_vec(valid.logit_multiplier(&cfg.model.temperature))[0] as f64,
        mean_cosine_camera: v.mean_cosine_camera,
        mean_cosine_lidar: v.mean_cosine_lidar,
        top1_lidar_to_camera: v.top1_l2c,
        top1_camera_to_lidar: v.top1_c2l,
        val_recall1_2d3d: v.recall1,
        pairs_per_s: t.pairs_per_s,
        seconds: t.started.elapsed().as_secs_f64(),
        collapsed: v.collapsed(),
    };

    // Weights, config, logs, then the resumable state: a kill between any two leaves a
    // run that resumes from its last complete state.
    let bytes = model_bytes(&valid, &cfg.model);
    write_atomic(&out.join(LAST_WEIGHTS), &bytes)?;
    let averaged = match cfg.average_from {
        // From epoch N on the best weights are the average, scored by its validation.
        Some(from) if epoch + 1 >= from => {
            average.add(&valid);
            let mean = average.apply(valid.clone());
            let v = validate(&mean, cfg, &run.val_set, axes, device)?;
            Some((model_bytes(&mean, &cfg.model), best.score(&v)))
        }
        _ => None,
    };
    if let Some((bytes, score)) = &averaged {
        state.best_metric = *score;
        state.best_epoch = epoch;
        write_atomic(&out.join(BEST_WEIGHTS), bytes)?;
    } else {
        let score = best.score(&v);
        // Also when no best weights exist yet (a first epoch whose metric is not finite).
        if score < state.best_metric || !out.join(BEST_WEIGHTS).is_file() {
            state.best_metric = score;
            state.best_epoch = epoch;
            write_atomic(&out.join(BEST_WEIGHTS), &bytes)?;
        }
    }
    state.averaged_epochs = average.epochs();
    state.epoch = epoch + 1;
    state.history.push(metrics.clone());
    let world = run.layout.world();
    // The config before the state: a run whose state exists always has its config, so
    // it can be resumed (a kill in between repeats this epoch).
    CheckpointConfig {
        format: CHECKPOINT_FORMAT.to_string(),
        tool_version: env!("CARGO_PKG_VERSION").into(),
        train: cfg.clone(),
        preprocessing: run.preprocessing.clone(),
        ground_axes: axes,
        inputs: run.inputs.clone(),
        train_files: data.train_files.clone(),
        val_files: data.val_files.clone(),
        epoch: state.epoch,
        best_metric: best.reported(state.best_metric),
        best_metric_name: best.name().into(),
        best_epoch: state.best_epoch,
        model_blake3: hash_bytes(&liploc_io::error::read_file(&out.join(BEST_WEIGHTS))?),
        data_parallel: (world > 1).then(|| DataParallel {
            replicas: world,
            nodes: run.layout.nodes.as_ref().map_or(1, |n| n.count),
            negatives: "gathered".into(),
        }),
        base_run: run.base_run.clone(),
    }
    .write(out)?;
    logs::write_logs(out, &state.history)?;
    state::save_state(out, model, opt, state, averaged.map(|(bytes, _)| bytes))?;
    Ok(metrics)
}

/// A run stopped by a signal during `epoch`: what is on disk, and how to go on.
fn stopped(out: &Path, epoch: usize) -> Error {
    let kept = if epoch == 0 {
        "no epoch was complete, so nothing is kept; start it again".to_string()
    } else {
        format!(
            "its state after epoch {} is on disk; continue with --resume {}",
            epoch - 1,
            out.display()
        )
    };
    Error::Stopped(format!("stopped by a signal during epoch {epoch}: {kept}"))
}

/// The training and validation frame sets: held-out files, or the release's random split
/// of the training frames.
fn open_sets(
    cfg: &TrainConfig,
    data: &TrainData,
    obs: &mut dyn Observer,
) -> Result<(Arc<FrameSet>, Arc<FrameSet>)> {
    let set = FrameSet::open(&data.train_files, cfg.cache_mb)?;
    for f in &set.readers {
        if f.len() < 2 {
            return Err(Error::invalid(
                f.path(),
                format!("holds {} frame(s); training needs at least 2", f.len()),
            ));
        }
    }
    let (mut train_set, val_set) = if data.val_files.is_empty() {
        // One decode of the files, the cached frames divided between the two sets.
        let (tr, va) = release_split(set.len(), cfg.val_fraction, cfg.val_seed);
        set.split(&tr, &va)?
    } else {
        (set, FrameSet::open(&data.val_files, cfg.cache_mb)?)
    };
    if let Some(cross) = &cfg.cross_drive {
        let paired = train_set.pair_across_drives(cross)?;
        if paired == 0 {
            return Err(Error::Usage(format!(
                "cross-drive pairs: no training frame lies within {} m of a frame of another drive \
                 of its shared world heading the same way; are the drives' poses in one world frame?",
                cross.radius_m
            )));
        }
        obs.info(&format!(
            "cross-drive pairs: {paired} of {} training frames have a scan of another drive \
             within {} m; {:.0} % of their pairs take one",
            train_set.len(),
            cross.radius_m,
            cross.share * 100.0
        ));
    }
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
    Ok((Arc::new(train_set), Arc::new(val_set)))
}

/// What a replica starts its epochs from.
struct Begun<B: AutodiffBackend> {
    model: LipLoc<B>,
    opt: Optimizers<B>,
    state: ResumeState,
    average: average::WeightAverage,
}

impl<B: AutodiffBackend> Begun<B> {
    /// Another replica's start on `device`: the same weights, optimiser state and schedule
    /// (the weight average is rank 0's alone).
    fn replica(&self, device: &B::Device) -> Self {
        // burn initialises a parameter on its first use, from the backend's one generator,
        // and a clone of an uninitialised parameter initialises apart: the replicas' threads
        // would draw at once, in no fixed order. Drawn here, in the modules' order, before
        // the first clone, every replica starts from the same weights and a run repeats.
        let _ = liploc_model::weights::named_tensors::<B, _>(&self.model);
        Begun {
            model: self.model.clone().fork(device),
            opt: self.opt.clone(),
            state: self.state.clone(),
            average: Default::default(),
        }
    }
}

/// The model, optimisers, state and weight average to start from: fresh (with initial
/// weights) or the run's last completed epoch. Only the writer makes the run directory.
fn begin<B: AutodiffBackend>(
    cfg: &TrainConfig,
    out: &Path,
    init: &InitWeights,
    start: Start,
    device: &B::Device,
    writes: bool,
) -> Result<Begun<B>> {
    B::seed(device, cfg.seed);
    let mut model: LipLoc<B> = LipLoc::new(&cfg.model, device);
    if let Temperature::Fixed { .. } = cfg.model.temperature {
        model.logit_scale = model.logit_scale.set_require_grad(false);
    }
    let opt = optimizers::<B>(cfg);
    if start == Start::Resume {
        let (model, opt, state, average) = state::load_state(out, model, opt, device)?;
        return Ok(Begun {
            model,
            opt,
            state,
            average,
        });
    }
    let model = state::load_init(model, init)?;
    if writes {
        std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    }
    Ok(Begun {
        model,
        opt,
        state: ResumeState::new(),
        average: Default::default(),
    })
}

/// One pass over the training batches; returns the model, the mean loss and the pairs
/// seen, or `None` when the observer asked to stop (the epoch abandoned).
#[allow(clippy::too_many_arguments)]
fn train_epoch<B: AutodiffBackend>(
    mut model: LipLoc<B>,
    opt: &mut Optimizers<B>,
    cfg: &TrainConfig,
    train_set: &Arc<FrameSet>,
    epoch: usize,
    lrs: [f64; 3],
    device: &B::Device,
    peer: &Peer,
    obs: &mut dyn Observer,
) -> Result<Option<(LipLoc<B>, f64, usize)>> {
    let started = Instant::now();
    // Dropout and every other random draw of this epoch depend on (seed, epoch) only, so a
    // resumed run repeats an uninterrupted one.
    B::seed(
        device,
        liploc_core::rng::hash(&[cfg.seed, epoch as u64, 0xe90c]),
    );
    let mut batches = match cfg.batch_drives {
        None => epoch_batches(train_set.len(), cfg.batch_size, cfg.seed, epoch),
        Some(k) => {
            let file_of: Vec<usize> = train_set.samples.iter().map(|s| s.file).collect();
            epoch_batches_by_drive(&file_of, cfg.batch_size, k, cfg.seed, epoch)
        }
    };
    if let Some(max) = cfg.max_steps_per_epoch {
        batches.truncate(max);
    }
    let spec = BatchSpec {
        camera_size: cfg.model.camera_input,
        lidar_size: cfg.model.lidar_input,
        input: cfg.input,
        augment: true,
        negatives: cfg.model.loss == LossKind::Triplet,
        positive_radius_m: cfg.positive_radius_m,
        cross_drive_share: cfg.cross_drive.as_ref().map_or(0.0, |c| c.share),
        seed: cfg.seed,
        epoch,
    };
    obs.epoch_start(epoch, batches.len());
    let (mut loss_sum, mut steps, mut pairs) = (0.0, 0usize, 0usize);
    let shard = Shard {
        index: peer.rank,
        count: peer.world,
    };
    for batch in prefetch(
        train_set.clone(),
        batches,
        spec,
        cfg.workers,
        cfg.prefetch,
        shard,
    ) {
        // All replicas go on only if every one read its shard and none was stopped.
        let (failed, stop) = (batch.is_err() as u8 as f32, obs.should_stop() as u8 as f32);
        let [failed, stop] = peer.agree::<B>(&[failed, stop], device)?[..] else {
            unreachable!("two values agreed")
        };
        let batch = batch?;
        if failed > 0.0 {
            return Err(Error::Failed(format!(
                "data-parallel replica {}: another replica could not read its shard of step {steps} (its error says why)",
                peer.rank
            )));
        }
        if stop > 0.0 {
            return Ok(None);
        }
        let (m, value) = step(model, opt, &cfg.model, &batch, lrs, device, peer)?;
        model = m;
        if !value.is_finite() {
            return Err(Error::Failed(format!(
                "loss became {value} at epoch {epoch} step {steps}; lower the learning rates"
            )));
        }
        loss_sum += value;
        steps += 1;
        pairs += cfg.batch_size;
        obs.step(value, pairs as f64 / started.elapsed().as_secs_f64());
    }
    // A stop asked for during the last step abandons the epoch, as during any other.
    if stop_agreed::<B>(peer, obs, device)? {
        return Ok(None);
    }
    Ok(Some((model, loss_sum / steps.max(1) as f64, pairs)))
}

/// Which validation metric picks the best weights: recall@1 at 20 m on held-out files
/// with poses, else the validation loss. Scores are "lower is better" (recall negated).
enum Criterion {
    Recall1,
    Loss,
}

impl Criterion {
    fn for_run(val_set: &FrameSet, data: &TrainData) -> Self {
        let posed = val_set
            .samples
            .iter()
            .filter(|s| s.position.is_some())
            .count();
        if posed >= 2 && !data.val_files.is_empty() {
            Criterion::Recall1
        } else {
            Criterion::Loss
        }
    }

    fn name(&self) -> &'static str {
        match self {
            Criterion::Recall1 => "val_recall1_2d3d",
            Criterion::Loss => "val_loss",
        }
    }

    fn score(&self, v: &Validation) -> f64 {
        match self {
            Criterion::Recall1 => -v.recall1.unwrap_or(0.0),
            Criterion::Loss => v.loss,
        }
    }

    /// The score as `config.json` reports it (recall un-negated).
    fn reported(&self, score: f64) -> f64 {
        match self {
            Criterion::Recall1 => -score,
            Criterion::Loss => score,
        }
    }
}
