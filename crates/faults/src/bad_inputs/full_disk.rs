//! A full disk: each stage that writes runs with its output already there (a copy of the
//! pipeline's) and the file-size limit (`RLIMIT_FSIZE`, SIGXFSZ ignored, so a write past
//! it fails as on a full disk) far below what it writes. A clean answer: exit 1, a message
//! naming the file and "no space", the previous output unchanged, no temporary left.
//! Training then resumes from its last complete state once the space is there.

use super::fixtures::copy_tree;
use super::{Case, Ctx, Setup};
use crate::pipeline::args as os;
use anyhow::{Context, Result};
use std::path::Path;

/// Smaller than any stage's output, larger than nothing.
const LIMIT_BYTES: u64 = 2048;

pub(super) fn cases(cx: &Ctx) -> Result<Vec<(Case, Setup)>> {
    let p = cx.p;
    let mut cases = Vec::new();
    for s in p.stages() {
        if s.stage == "synth" || s.stage == "train" {
            continue; // synth: a dataset root, not an output of the pipeline's formats
        }
        let d = cx.case_dir()?;
        let name = s.output.file_name().context("output name")?.to_owned();
        let out = d.join(&name);
        copy_all(&s.output, &out)?;
        let run = s.with_output(&out);
        cases.push((
            Case {
                name: format!("full disk under {} ({})", s.stage, name.to_string_lossy()),
                stage: s.stage,
                program: run.program,
                args: run.args,
                code: 1,
                needles: vec![name.to_string_lossy().into_owned(), "no space".into()],
                output: out,
            },
            Setup::FileSizeLimit(LIMIT_BYTES),
        ));
    }
    // Training: a resumed run that cannot write its next epoch keeps the last complete
    // one, and resumes from it when it can.
    let d = cx.case_dir()?;
    let run = d.join("run");
    copy_all(&p.path("run"), &run)?;
    let epochs: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("config.json"))?)?;
    let next = (epochs["epoch"].as_u64().context("run epoch")? + 1).to_string();
    let resume = os(&[&"--resume", &run, &"--epochs", &next, &"-q"]);
    let train = p.exe("liploc-train");
    cases.push((
        Case {
            name: "full disk under train --resume".into(),
            stage: "train",
            program: train.clone(),
            args: resume.clone(),
            code: 1,
            needles: vec!["run".into(), "no space".into()],
            output: run.clone(),
        },
        Setup::FileSizeLimit(LIMIT_BYTES),
    ));
    cases.push((
        Case {
            name: "train --resume once there is space again".into(),
            stage: "train",
            program: train,
            args: resume,
            code: 0,
            needles: vec![],
            output: run,
        },
        Setup::None,
    ));
    Ok(cases)
}

/// A copy of a pipeline output, file or directory.
fn copy_all(from: &Path, to: &Path) -> Result<()> {
    if from.is_file() {
        std::fs::copy(from, to).with_context(|| format!("copying {}", from.display()))?;
        return Ok(());
    }
    copy_tree(from, to)
}
