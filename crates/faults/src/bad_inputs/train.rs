//! Bad inputs of `liploc-train`: Broken frames files (bit flips, truncation, a newer format, no frames) and bad arguments.

use super::{Case, Ctx};
use crate::pipeline::{args as os, TINY_TRAINING};
use anyhow::Result;
use liploc_core::frames::{FramesMeta, FramesReader, FramesWriter};
use std::ffi::OsString;
use std::path::{Path, PathBuf};

pub(super) fn cases(cx: &Ctx) -> Result<Vec<Case>> {
    let p = cx.p;
    let train = p.exe("liploc-train");
    let case_dir = || cx.case_dir();
    let mut cases = Vec::new();
    let f0 = p.path("f0.mcap");
    let train_args = |frames: &Path, out: &Path| {
        let mut a = os(&[&"--frames", &frames, &"--out", &out, &"--epochs", &"1"]);
        a.extend(TINY_TRAINING.iter().map(OsString::from));
        a
    };
    let train_case = |name: &str,
                      code: i32,
                      needles: Vec<String>,
                      make: &dyn Fn(&Path) -> Result<PathBuf>,
                      extra: &[&str]|
     -> Result<Case> {
        let d = case_dir()?;
        let frames = make(&d)?;
        let out = d.join("run");
        let mut args = train_args(&frames, &out);
        args.extend(extra.iter().map(OsString::from));
        Ok(Case {
            name: name.into(),
            stage: "train",
            program: train.clone(),
            args,
            code,
            needles,
            output: out,
        })
    };
    cases.push(train_case(
        "bit-flipped frames MCAP",
        1,
        vec!["bad.mcap".into()],
        &|d| {
            let mut b = std::fs::read(&f0)?;
            let at = b.len() / 2;
            b[at] ^= 0x55;
            let p = d.join("bad.mcap");
            std::fs::write(&p, b)?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(train_case(
        "truncated frames MCAP",
        1,
        vec!["bad.mcap".into()],
        &|d| {
            let b = std::fs::read(&f0)?;
            let p = d.join("bad.mcap");
            std::fs::write(&p, &b[..b.len() * 2 / 3])?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(train_case(
        "frames MCAP of format version 2",
        1,
        vec!["v2.mcap".into(), "liploc.frames/2".into(), "newer".into()],
        &|d| {
            let p = d.join("v2.mcap");
            let r = FramesReader::open(&f0)?;
            let mut w = FramesWriter::create_with_version(&p, 2)?;
            for f in r.iter() {
                w.write_frame(&f?)?;
            }
            w.finish(r.meta().clone())?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(train_case(
        "empty frames file",
        1,
        vec!["empty.mcap".into(), "at least 2".into()],
        &|d| {
            let p = d.join("empty.mcap");
            let meta: FramesMeta = FramesReader::open(&f0)?.meta().clone();
            FramesWriter::create(&p)?.finish(meta)?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(train_case(
        "--val-fraction 1.5",
        2,
        vec!["--val-fraction".into()],
        &|_| Ok(f0.clone()),
        &["--val-fraction", "1.5"],
    )?);
    cases.push(train_case(
        "--temperature 0",
        2,
        vec!["--temperature".into()],
        &|_| Ok(f0.clone()),
        &["--temperature", "0"],
    )?);
    {
        let d = case_dir()?;
        let list = d.join("list.json");
        std::fs::write(&list, "[\"f0.mcap\",")?;
        let out = d.join("run");
        cases.push(Case {
            name: "--frames-list that is not JSON".into(),
            stage: "train",
            program: train.clone(),
            args: os(&[&"--frames-list", &list, &"--out", &out, &"-q"]),
            code: 1,
            needles: vec!["list.json".into()],
            output: out,
        });
        let notes = d.join("notes");
        std::fs::create_dir_all(&notes)?;
        std::fs::write(notes.join("todo.txt"), "keep")?;
        cases.push(Case {
            name: "--resume of a folder that is not a run".into(),
            stage: "train",
            program: train.clone(),
            args: os(&[&"--resume", &notes, &"-q"]),
            code: 1,
            needles: vec!["config.json".into()],
            output: notes.join("config.json"),
        });
    }
    Ok(cases)
}
