//! What a run is asked to do, checked before anything is written: the data files, that
//! they were preprocessed alike, and that a resumed run keeps its configuration.

use liploc_checkpoint::{BaseRun, CheckpointConfig, TrainConfig, BEST_WEIGHTS};
use liploc_core::json::{differing_key, lookup};
use liploc_core::provenance::hash_file;
use liploc_core::{Error, Result};
use std::path::{Path, PathBuf};

/// Where the data comes from.
pub struct TrainData {
    pub train_files: Vec<PathBuf>,
    /// Held-out validation files; empty: a split of the training frames.
    pub val_files: Vec<PathBuf>,
}

impl TrainData {
    pub fn all_files(&self) -> Vec<PathBuf> {
        self.train_files
            .iter()
            .chain(&self.val_files)
            .cloned()
            .collect()
    }
}

/// The preprocessing parameters and ground axes shared by all `files` (refuses a mix).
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
                    f0.display(),
                    f.display(),
                    lookup(p0, &differs),
                    lookup(&p, &differs)
                )));
            }
            _ => {}
        }
    }
    let (_, p, axes) = first.ok_or_else(|| Error::Usage("no frames files given".into()))?;
    Ok((p, axes))
}

/// How a run starts with respect to its output directory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Start {
    /// A new run: the directory must not hold anything yet.
    New,
    /// Start over in a directory that holds an earlier liploc run (`--force`).
    Replace,
    /// Continue the run in the directory from its last completed epoch (`--resume`).
    Resume,
}

/// The files a run directory is made of (what [`Start::Replace`] removes).
const RUN_FILES: [&str; 6] = [
    "config.json",
    "model.safetensors",
    "last.safetensors",
    "metrics.jsonl",
    "loss.svg",
    "lr.svg",
];

/// Refuse to train into a directory that holds something, unless it is an earlier run
/// and the caller asked to replace it; then remove that run's files.
pub fn prepare_out(out: &Path, start: Start) -> Result<()> {
    let holds_something = std::fs::read_dir(out)
        .map(|mut d| d.next().is_some())
        .unwrap_or(out.exists());
    if start == Start::Resume || !holds_something {
        return Ok(());
    }
    if is_unfinished_run(out) {
        // Killed before its first epoch completed: nothing of value to keep.
        return Ok(());
    }
    let is_run = CheckpointConfig::read(out).is_ok();
    match (is_run, start) {
        (true, Start::Replace) => {
            for f in RUN_FILES {
                let p = out.join(f);
                if p.exists() {
                    std::fs::remove_file(&p).map_err(|e| Error::io(&p, e))?;
                }
            }
            let state = out.join("state");
            if state.exists() {
                std::fs::remove_dir_all(&state).map_err(|e| Error::io(&state, e))?;
            }
            Ok(())
        }
        (true, _) => Err(Error::Usage(format!(
            "{} already holds a run; continue it with --resume {} or start over with --force",
            out.display(),
            out.display()
        ))),
        (false, _) => Err(Error::Usage(format!(
            "{} exists and is not a liploc run directory; give a new --out",
            out.display()
        ))),
    }
}

/// A directory that holds only what a run writes before its first epoch is complete: run
/// files but no `config.json` (written with the first complete epoch), `state/`, and
/// temporary files.
fn is_unfinished_run(out: &Path) -> bool {
    if out.join("config.json").exists() {
        return false;
    }
    let Ok(entries) = std::fs::read_dir(out) else {
        return false;
    };
    entries.flatten().all(|e| {
        let name = e.file_name().to_string_lossy().into_owned();
        name.contains(".tmp-") || name == "state" || RUN_FILES.contains(&name.as_str())
    })
}

/// A resumed run must keep its configuration (only the number of epochs may change) and
/// its inputs (the frames files' blake3 recorded when it started).
pub fn check_resumable(out: &Path, cfg: &TrainConfig) -> Result<()> {
    let previous = CheckpointConfig::read(out)?;
    for input in &previous.inputs {
        let path = Path::new(&input.path);
        let now = hash_file(path)?;
        if now != input.blake3 {
            return Err(Error::invalid(
                path,
                format!(
                    "changed since {} was started (blake3 {now}, recorded {}); restore it, or start over with --force",
                    out.display(),
                    input.blake3
                ),
            ));
        }
    }
    match cfg.resume_change(&previous.train) {
        None => Ok(()),
        Some(change) => Err(Error::Usage(format!(
            "{} was trained with another configuration ({change}); resume with the same settings",
            out.display()
        ))),
    }
}

/// The trained run this one goes on from: `base` (a new run adapted from it), or what a
/// resumed run recorded. Its frames must have been preprocessed as the base run's were:
/// the weights learnt that input.
pub fn base_run(
    base: Option<&Path>,
    out: &Path,
    start: Start,
    preprocessing: &serde_json::Value,
) -> Result<Option<BaseRun>> {
    if start == Start::Resume {
        return Ok(CheckpointConfig::read(out)?.base_run);
    }
    let Some(dir) = base else {
        return Ok(None);
    };
    let config = CheckpointConfig::read(dir)?;
    if let Some(differs) = differing_key(&config.preprocessing, preprocessing) {
        return Err(Error::Usage(format!(
            "the frames were preprocessed otherwise than those {} trained on ({differs}: {} vs {}); \
             preprocess them alike",
            dir.display(),
            lookup(preprocessing, &differs),
            lookup(&config.preprocessing, &differs)
        )));
    }
    Ok(Some(BaseRun {
        run: dir.to_path_buf(),
        model_blake3: hash_file(&dir.join(BEST_WEIGHTS))?,
        epochs: config.epoch,
    }))
}
