//! kill -9 (or SIGTERM, as a scheduler's preemption) at seeded random moments, then: the
//! output is absent or whole, the rerun completes, and it equals an uninterrupted run.
//! After SIGTERM also: the stage exited with its documented code (143, the trainer 75)
//! and left no temporary files.

use crate::pipeline::{Pipeline, StageRun};
use anyhow::{bail, Context, Result};
use liploc_core::rng::Rng;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// How a stage is stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Signal {
    /// SIGKILL: no chance to clean up.
    #[default]
    Kill,
    /// SIGTERM: a clean stop (a scheduler's preemption).
    Term,
}

impl Signal {
    /// The signal's name, as `kill -s` takes it.
    pub fn name(self) -> &'static str {
        match self {
            Signal::Kill => "SIGKILL",
            Signal::Term => "SIGTERM",
        }
    }
}

/// The exit code of a stage stopped by SIGTERM: 128 + 15, the trainer 75 (resumable).
const TERM_EXIT: i32 = 143;

/// What the kills of one stage showed.
#[derive(Debug, Clone, Default)]
pub struct KillOutcome {
    pub signal: Signal,
    pub stage: String,
    pub output: String,
    /// Kills tried, and how many of them landed while the process ran.
    pub tried: usize,
    pub landed: usize,
    /// Kills after which every check passed.
    pub survived: usize,
    pub failures: Vec<String>,
    /// Temporary files the killed processes left beside the output (ignored by reruns).
    pub leftover_temporaries: usize,
    pub reference_seconds: f64,
    /// The longest time from SIGTERM to the process's exit.
    pub max_stop_seconds: f64,
}

/// Every file under `root` (or `root` itself), by relative path.
pub(crate) fn snapshot(root: &Path) -> Result<BTreeMap<String, Vec<u8>>> {
    let mut out = BTreeMap::new();
    if root.is_file() {
        out.insert(String::new(), std::fs::read(root)?);
        return Ok(out);
    }
    let mut todo = vec![root.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d)? {
            let p = e?.path();
            if p.is_dir() {
                todo.push(p);
            } else {
                let rel = p.strip_prefix(root)?.display().to_string();
                out.insert(rel, std::fs::read(&p)?);
            }
        }
    }
    Ok(out)
}

fn remove(p: &Path) {
    if p.is_dir() {
        let _ = std::fs::remove_dir_all(p);
    } else {
        let _ = std::fs::remove_file(p);
    }
}

fn is_temporary(name: &str) -> bool {
    name.contains(".tmp-") || name.contains(".old-")
}

/// Temporary files anywhere under `dir`.
pub(crate) fn temporaries(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            usize::from(is_temporary(&name))
                + if e.path().is_dir() && !is_temporary(&name) {
                    temporaries(&e.path())
                } else {
                    0
                }
        })
        .sum()
}

/// Is what a killed stage left at its output path whole? Absent counts as whole.
pub fn check_output(p: &Pipeline, s: &StageRun) -> Result<()> {
    let out = &s.output;
    if !out.exists() {
        return Ok(());
    }
    match s.stage {
        // A bag is written whole or not at all, beside the staging frames it is made of.
        "synth" | "synth (rosbag)" => {
            for (rel, bytes) in snapshot(out)? {
                if is_temporary(&rel) {
                    continue;
                }
                if rel.ends_with(".mcap") {
                    let rec = liploc_rosbag::Recording::open(&out.join(&rel))?;
                    let topics: Vec<&str> = rec.topics.keys().map(String::as_str).collect();
                    rec.for_each(&topics, |_| Ok(()))?;
                }
                if rel.ends_with(".bin") && (bytes.is_empty() || bytes.len() % 16 != 0) {
                    bail!("{rel}: partial scan ({} bytes)", bytes.len());
                }
                if rel.ends_with(".png") {
                    liploc_datasets::decode_image(Path::new(&rel), &bytes)?;
                }
                if rel.ends_with(".json") {
                    serde_json::from_slice::<serde_json::Value>(&bytes)
                        .with_context(|| format!("{rel}: partial JSON"))?;
                }
            }
        }
        "preprocess" | "preprocess (rosbag)" => {
            let r = liploc_core::frames::FramesReader::open(out)?;
            for f in r.iter() {
                f?;
            }
        }
        "train" => {
            // A run directory with a config must load (liploc-export loads its weights).
            if out.join("config.json").exists() {
                let tmp = p.path("check.safetensors");
                let o = std::process::Command::new(p.exe("liploc-export"))
                    .arg(out)
                    .arg("--out")
                    .arg(&tmp)
                    .output()?;
                remove(&tmp);
                if !o.status.success() {
                    bail!(
                        "the run does not load: {}",
                        String::from_utf8_lossy(&o.stderr)
                    );
                }
            }
            if out.join("state/latest").exists() {
                let name = std::fs::read_to_string(out.join("state/latest"))?;
                if !out
                    .join("state")
                    .join(name.trim())
                    .join("state.json")
                    .is_file()
                {
                    bail!("state/latest points to an incomplete state directory");
                }
            }
        }
        "embed" => {
            liploc_core::embeddings::Embeddings::read(out)?;
        }
        "retrieve" => {
            liploc_core::embeddings::TopK::read(out)?;
        }
        "evaluate" => {
            let v: serde_json::Value =
                serde_json::from_slice(&std::fs::read(out.join("report.json"))?)?;
            if v["format"] != "liploc.report/1" {
                bail!("report.json has format {}", v["format"]);
            }
            for f in ["report.md", "recall.svg", "strip.png"] {
                if !out.join(f).is_file() {
                    bail!("report without {f}");
                }
            }
        }
        "export" => {
            let bytes = std::fs::read(out)?;
            safetensors::SafeTensors::deserialize(&bytes).context("partial export")?;
        }
        "embed-map" => {
            liploc_core::map::Map::read(out)?;
        }
        "localize" => {
            let v: serde_json::Value =
                serde_json::from_slice(&std::fs::read(out.join("localization.json"))?)?;
            if v["format"] != "liploc.localization/1" {
                bail!("localization.json has format {}", v["format"]);
            }
            for line in std::fs::read_to_string(out.join("poses.jsonl"))?.lines() {
                serde_json::from_str::<serde_json::Value>(line).context("partial poses.jsonl")?;
            }
            // A finished MCAP file ends with the format's magic bytes, as it starts.
            let mcap = std::fs::read(out.join("localization.mcap"))?;
            if !mcap.ends_with(b"\x89MCAP0\r\n") {
                bail!("localization.mcap is not a finished MCAP file");
            }
        }
        other => bail!("no check for stage {other}"),
    }
    Ok(())
}

/// A localization directory's snapshot with `timing_s` taken out of localization.json.
fn without_timing(mut files: BTreeMap<String, Vec<u8>>) -> Result<BTreeMap<String, Vec<u8>>> {
    if let Some(bytes) = files.get_mut("localization.json") {
        let mut v: serde_json::Value = serde_json::from_slice(bytes)?;
        if let Some(o) = v.as_object_mut() {
            o.remove("timing_s");
        }
        *bytes = serde_json::to_vec(&v)?;
    }
    Ok(files)
}

/// After SIGTERM: the documented exit code (a stage that had already finished exits 0),
/// and no temporary files left behind.
fn stopped_cleanly(s: &StageRun, code: Option<i32>, new_temporaries: usize) -> Result<()> {
    let expected: &[i32] = if s.stage == "train" {
        // 143 when the signal came before the training loop (reading the frames).
        &[liploc_cli::stop::PREEMPTED_EXIT, TERM_EXIT, 0]
    } else {
        &[TERM_EXIT, 0]
    };
    if !code.is_some_and(|c| expected.contains(&c)) {
        bail!("SIGTERM: exit {code:?}, expected one of {expected:?}");
    }
    if new_temporaries > 0 {
        bail!("SIGTERM left {new_temporaries} temporary files");
    }
    Ok(())
}

/// Per-epoch (train loss, validation loss) of a run directory.
fn losses(run: &Path) -> Result<Vec<(f64, f64)>> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl"))?;
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l)?;
            Ok((
                v["train_loss"].as_f64().context("train_loss")?,
                v["val_loss"].as_f64().context("val_loss")?,
            ))
        })
        .collect()
}

/// The rerun after a kill: the trainer resumes when a state exists, else starts over.
fn rerun(p: &Pipeline, s: &StageRun) -> Result<()> {
    if s.stage == "train" {
        let mut cmd = if s.output.join("state/latest").exists() {
            let mut c = std::process::Command::new(p.exe("liploc-train"));
            c.arg("--resume").arg(&s.output).arg("-q");
            c
        } else {
            let mut c = s.command();
            c.arg("--force");
            c
        };
        let o = cmd.output()?;
        if !o.status.success() {
            bail!("rerun failed: {}", String::from_utf8_lossy(&o.stderr));
        }
        return Ok(());
    }
    s.run()
}

fn compare(s: &StageRun, reference: &Path) -> Result<()> {
    if s.stage == "train" {
        let (a, b) = (losses(reference)?, losses(&s.output)?);
        if a.len() != b.len() {
            bail!(
                "{} epochs after the rerun, {} uninterrupted",
                b.len(),
                a.len()
            );
        }
        for (e, (x, y)) in a.iter().zip(&b).enumerate() {
            if (x.0 - y.0).abs() > 1e-5 || (x.1 - y.1).abs() > 1e-5 {
                bail!("epoch {e}: losses {y:?} after the rerun, {x:?} uninterrupted");
            }
        }
        return Ok(());
    }
    let (a, b) = (snapshot(reference)?, snapshot(&s.output)?);
    let a: BTreeMap<_, _> = a.into_iter().filter(|(k, _)| !is_temporary(k)).collect();
    let b: BTreeMap<_, _> = b.into_iter().filter(|(k, _)| !is_temporary(k)).collect();
    // The localization record's timings are the one thing a rerun may change.
    let (a, b) = if s.stage == "localize" {
        (without_timing(a)?, without_timing(b)?)
    } else {
        (a, b)
    };
    if a.keys().ne(b.keys()) {
        bail!("other files than an uninterrupted run");
    }
    if let Some((k, _)) = a.iter().find(|(k, v)| b[*k] != **v) {
        bail!(
            "{} differs from an uninterrupted run",
            if k.is_empty() { "the output" } else { k }
        );
    }
    Ok(())
}

/// Kill `s` `kills` times; its output exists (whole) afterwards, as for the next stage.
pub fn kill_stage(
    p: &Pipeline,
    s: &StageRun,
    kills: usize,
    seed: u64,
    signal: Signal,
) -> Result<KillOutcome> {
    let reference: PathBuf = s.output.with_extension("reference");
    remove(&s.output);
    remove(&reference);
    let started = Instant::now();
    s.run()?;
    let t = started.elapsed();
    std::fs::rename(&s.output, &reference)?;
    let mut outcome = KillOutcome {
        stage: s.stage.into(),
        output: s
            .output
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .into(),
        reference_seconds: t.as_secs_f64(),
        signal,
        ..KillOutcome::default()
    };
    let salt = u64::from(signal == Signal::Term);
    let mut rng = Rng::from_parts(&[seed, s.output.to_string_lossy().len() as u64, salt]);
    let parent = s.output.parent().unwrap_or(Path::new(".")).to_path_buf();
    let before = temporaries(&parent);
    for k in 0..kills {
        // Even kills start from nothing; odd ones overwrite the previous output (the
        // old one must survive whole: atomic rename, or the report's directory swap).
        if k % 2 == 0 || s.stage == "train" {
            remove(&s.output);
        } else if !s.output.exists() {
            s.run()?;
        }
        let mut child = s
            .command()
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()?;
        let begun = Instant::now();
        // Odd kills of the trainer wait for a state directory being written.
        let on_state = s.stage == "train" && k % 2 == 1;
        let delay = t.mul_f64(rng.range(0.02, 0.98));
        // SIGTERM before the handlers are installed (the first microseconds) would be
        // the default action, a kill; the harness measures the handled stop.
        let delay = match signal {
            Signal::Term => delay.max(Duration::from_millis(20)),
            Signal::Kill => delay,
        };
        loop {
            if child.try_wait()?.is_some() {
                break;
            }
            let writing_state = on_state
                && std::fs::read_dir(s.output.join("state"))
                    .map(|d| {
                        d.flatten()
                            .any(|e| is_temporary(&e.file_name().to_string_lossy()))
                    })
                    .unwrap_or(false);
            if writing_state || (!on_state && begun.elapsed() >= delay) || begun.elapsed() > t * 2 {
                break;
            }
            std::thread::sleep(Duration::from_micros(if on_state { 200 } else { 1000 }));
        }
        outcome.tried += 1;
        let mut stop = Ok(());
        if child.try_wait()?.is_none() {
            outcome.landed += 1;
            match signal {
                Signal::Kill => child.kill()?,
                Signal::Term => {
                    let sent = Instant::now();
                    // SAFETY: kill(2) on our own child's pid, which has not been reaped.
                    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
                    let status = child.wait()?;
                    outcome.max_stop_seconds =
                        outcome.max_stop_seconds.max(sent.elapsed().as_secs_f64());
                    stop = stopped_cleanly(
                        s,
                        status.code(),
                        temporaries(&parent).saturating_sub(before),
                    );
                }
            }
        }
        child.wait()?;
        let result = stop
            .and_then(|_| check_output(p, s))
            .context("after the kill")
            .and_then(|_| rerun(p, s).context("rerun"))
            .and_then(|_| compare(s, &reference));
        match result {
            Ok(()) => outcome.survived += 1,
            Err(e) => outcome.failures.push(format!(
                "kill {k} at {:.2} s: {e:#}",
                begun.elapsed().as_secs_f64()
            )),
        }
    }
    outcome.leftover_temporaries = temporaries(&parent).saturating_sub(before);
    // Leave the uninterrupted output in place for the later stages.
    remove(&s.output);
    std::fs::rename(&reference, &s.output)?;
    Ok(outcome)
}
