//! Second writers: a stage started into an output that another process is writing (its
//! lock held by this harness while the stage runs) is refused, naming the holder, and
//! writes nothing; a lock file left by a killed process is taken over with a warning.

use super::{Case, Ctx, Setup};
use crate::pipeline::{args as os, TINY_TRAINING};
use anyhow::Result;
use std::ffi::OsString;
use std::path::PathBuf;

/// Each case with the output whose lock the harness holds while it runs (none: the lock
/// file is only left behind, as SIGKILL leaves it).
pub(super) fn cases(cx: &Ctx) -> Result<Vec<(Case, Setup)>> {
    let p = cx.p;
    let holder = vec![
        "is being written by".to_string(),
        "liploc-faults".to_string(),
    ];
    let mut cases = Vec::new();

    let d = cx.case_dir()?;
    let run = d.join("run");
    let mut args = os(&[
        &"--frames",
        &p.path("f0.mcap"),
        &"--out",
        &run,
        &"--epochs",
        &"1",
    ]);
    args.extend(TINY_TRAINING.iter().map(OsString::from));
    cases.push((
        Case {
            name: "second liploc-train into one run directory".into(),
            stage: "train",
            program: p.exe("liploc-train"),
            args,
            code: 1,
            needles: holder.clone(),
            output: run.clone(),
        },
        Setup::HeldLock(run),
    ));

    let evaluate = |out: &PathBuf| {
        os(&[
            &"--topk",
            &p.path("t.topk.safetensors"),
            &"--query",
            &p.path("q.emb.safetensors"),
            &"--database",
            &p.path("d.emb.safetensors"),
            &"--out",
            out,
            &"-q",
        ])
    };
    let d = cx.case_dir()?;
    let report = d.join("report");
    cases.push((
        Case {
            name: "second liploc-evaluate into one --out".into(),
            stage: "evaluate",
            program: p.exe("liploc-evaluate"),
            args: evaluate(&report),
            code: 1,
            needles: holder.clone(),
            output: report.join("report.json"),
        },
        Setup::HeldLock(report),
    ));

    let d = cx.case_dir()?;
    let loc = d.join("loc");
    cases.push((
        Case {
            name: "second liploc-localize into one --out".into(),
            stage: "localize",
            program: p.exe("liploc-localize"),
            args: os(&[
                &"--checkpoint",
                &p.path("run"),
                &"--map",
                &p.path("town.map.safetensors"),
                &"--frames",
                &p.path("f1.mcap"),
                &"--out",
                &loc,
                &"-q",
            ]),
            code: 1,
            needles: holder,
            output: loc.clone(),
        },
        Setup::HeldLock(loc),
    ));

    // What SIGKILL leaves: the lock file naming a dead process, and no lock held.
    let d = cx.case_dir()?;
    let report = d.join("report");
    std::fs::write(
        liploc_io::lock::lock_path(&report),
        "liploc-evaluate (pid 4194300, host gone, started 1970-01-01 00:00:00 UTC)",
    )?;
    cases.push((
        Case {
            name: "lock file of a killed liploc-evaluate is taken over".into(),
            stage: "evaluate",
            program: p.exe("liploc-evaluate"),
            args: evaluate(&report),
            code: 0,
            needles: vec!["took over the lock".into(), "pid 4194300".into()],
            output: report.join("report.json"),
        },
        Setup::None,
    ));
    Ok(cases)
}
