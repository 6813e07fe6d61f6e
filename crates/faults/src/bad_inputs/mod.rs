//! The catalogue of bad inputs: each case breaks one file (or argument) and runs the stage
//! that reads it. A clean answer is the expected exit code, a message on stderr that names
//! the file (and frame, where there is one), and nothing at the output path.
//!
//! One file per stage builds that stage's cases; [`fixtures`] holds what they are built from.

mod embed;
mod evaluate;
mod export;
mod fixtures;
mod full_disk;
mod localize;
mod preprocess;
mod retrieve;
mod rosbag;
mod train;
mod writers;

use crate::pipeline::Pipeline;
use anyhow::{Context, Result};
use std::cell::Cell;
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::Command;

/// What one case expects and what it got.
#[derive(Debug, Clone)]
pub struct CaseOutcome {
    pub name: String,
    pub stage: String,
    pub expected_code: i32,
    pub code: Option<i32>,
    pub message: String,
    pub clean: bool,
    pub problems: Vec<String>,
}

struct Case {
    name: String,
    stage: &'static str,
    program: PathBuf,
    args: Vec<OsString>,
    code: i32,
    /// Each must appear in stderr (file names, frame numbers, the remedy).
    needles: Vec<String>,
    output: PathBuf,
}

/// What the harness arranges around a case's run.
pub(super) enum Setup {
    None,
    /// Hold the writer lock of this output (a first writer, as far as the stage can tell).
    HeldLock(PathBuf),
    /// Run the stage with this file-size limit, writes past it failing as on a full disk.
    FileSizeLimit(u64),
}

/// What every stage's cases are built from.
struct Ctx<'a> {
    p: &'a Pipeline,
    dir: &'a Path,
    /// Tiny worlds of the KITTI-360 and KITTI layouts.
    w360: PathBuf,
    wk: PathBuf,
    cases_made: Cell<usize>,
}

impl Ctx<'_> {
    /// A new empty folder for one case.
    fn case_dir(&self) -> std::io::Result<PathBuf> {
        self.cases_made.set(self.cases_made.get() + 1);
        let d = self.dir.join(format!("case-{:02}", self.cases_made.get()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).map(|_| d)
    }
}

/// Build every case's broken inputs under `dir` (tiny worlds, copies of the pipeline's files),
/// each with the output whose writer lock the harness holds while it runs, if any.
fn cases(p: &Pipeline, dir: &Path) -> Result<Vec<(Case, Setup)>> {
    let cx = Ctx {
        p,
        dir,
        w360: dir.join("world360"),
        wk: dir.join("worldkitti"),
        cases_made: Cell::new(0),
    };
    let synth = p.exe("liploc-synth");
    fixtures::tiny_world(&synth, &cx.w360, "kitti360", "0")?;
    fixtures::tiny_world(&synth, &cx.wk, "kitti", "00")?;
    let mut cases = Vec::new();
    for stage in [
        preprocess::cases,
        rosbag::cases,
        train::cases,
        embed::cases,
        retrieve::cases,
        evaluate::cases,
        export::cases,
        localize::cases,
    ] {
        cases.extend(stage(&cx)?.into_iter().map(|c| (c, Setup::None)));
    }
    cases.extend(writers::cases(&cx)?);
    cases.extend(full_disk::cases(&cx)?);
    Ok(cases)
}

/// Run every case.
pub fn run_all(p: &Pipeline, dir: &Path) -> Result<Vec<CaseOutcome>> {
    std::fs::create_dir_all(dir)?;
    let mut out = Vec::new();
    for (c, setup) in cases(p, dir).context("making the bad inputs")? {
        let before = crate::kills::snapshot(&c.output).ok();
        let parent = c.output.parent().unwrap_or(Path::new(".")).to_path_buf();
        let temporaries = crate::kills::temporaries(&parent);
        let mut command = Command::new(&c.program);
        command.args(&c.args);
        let mut first_writer = None;
        match setup {
            Setup::None => {}
            Setup::HeldLock(ref out) => {
                first_writer = Some(liploc_io::lock::OutputLock::acquire(out, "liploc-faults")?)
            }
            Setup::FileSizeLimit(bytes) => limit_file_size(&mut command, bytes),
        }
        let o = command.output()?;
        drop(first_writer);
        let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
        let mut problems = Vec::new();
        if o.status.code() != Some(c.code) {
            problems.push(format!("exit {:?}, expected {}", o.status.code(), c.code));
        }
        for n in &c.needles {
            if !stderr.contains(n.as_str()) {
                problems.push(format!("message lacks '{n}'"));
            }
        }
        // A refused run leaves the output as it found it: absent, or the previous one.
        if c.code != 0 {
            match &before {
                Some(previous)
                    if crate::kills::snapshot(&c.output).ok().as_ref() != Some(previous) =>
                {
                    problems.push(format!("the previous {} changed", c.output.display()))
                }
                None if c.output.exists() => {
                    problems.push(format!("{} was written", c.output.display()))
                }
                _ => {}
            }
        }
        let left = crate::kills::temporaries(&parent).saturating_sub(temporaries);
        if left > 0 {
            problems.push(format!(
                "{left} temporary files left in {}",
                parent.display()
            ));
        }
        if stderr.contains("panicked") || stderr.contains("RUST_BACKTRACE") {
            problems.push("panicked".into());
        }
        out.push(CaseOutcome {
            name: c.name,
            stage: c.stage.into(),
            expected_code: c.code,
            code: o.status.code(),
            message: stderr
                .lines()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("")
                .to_string(),
            clean: problems.is_empty(),
            problems,
        });
    }
    Ok(out)
}

/// Writes past `bytes` fail with EFBIG in the child (SIGXFSZ ignored, so the write
/// returns an error instead of killing the process), as writes to a full disk fail.
fn limit_file_size(command: &mut Command, bytes: u64) {
    use std::os::unix::process::CommandExt;
    // SAFETY: between fork and exec only async-signal-safe calls (signal, setrlimit).
    unsafe {
        command.pre_exec(move || {
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            let limit = libc::rlimit {
                rlim_cur: bytes,
                rlim_max: bytes,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &limit) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}
