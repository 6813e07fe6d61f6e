//! Bad inputs of `liploc-embed`: Broken checkpoints (config against weights, not JSON, a newer format, truncated weights) and frames that do not fit the run.

use super::fixtures::copy_tree;
use super::{Case, Ctx};
use crate::pipeline::args as os;
use anyhow::Result;
use std::path::{Path, PathBuf};
use std::process::Command;

pub(super) fn cases(cx: &Ctx) -> Result<Vec<Case>> {
    let p = cx.p;
    let (embed, pre, dir) = (p.exe("liploc-embed"), p.exe("liploc-preprocess"), cx.dir);
    let w360 = &cx.w360;
    let case_dir = || cx.case_dir();
    let mut cases = Vec::new();
    let run = p.path("run");
    let embed_case = |name: &str,
                      code: i32,
                      needles: Vec<String>,
                      breaker: &dyn Fn(&Path) -> Result<()>,
                      frames: Option<PathBuf>|
     -> Result<Case> {
        let d = case_dir()?;
        let ck = d.join("run");
        copy_tree(&run, &ck)?;
        breaker(&ck)?;
        let out = d.join("e.safetensors");
        let frames = frames.unwrap_or_else(|| p.path("f1.mcap"));
        Ok(Case {
            name: name.into(),
            stage: "embed",
            program: embed.clone(),
            args: os(&[
                &"--checkpoint",
                &ck,
                &"--frames",
                &frames,
                &"--modality",
                &"lidar",
                &"--out",
                &out,
                &"-q",
            ]),
            code,
            needles,
            output: out,
        })
    };
    let edit_config = |ck: &Path, f: &dyn Fn(&mut serde_json::Value)| -> Result<()> {
        let p = ck.join("config.json");
        let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p)?)?;
        f(&mut v);
        Ok(std::fs::write(&p, serde_json::to_vec_pretty(&v)?)?)
    };
    cases.push(embed_case(
        "checkpoint whose config does not match its weights",
        1,
        vec!["model.safetensors".into(), "does not fit".into()],
        &|ck| edit_config(ck, &|v| v["train"]["model"]["projection_dim"] = 64.into()),
        None,
    )?);
    cases.push(embed_case(
        "checkpoint config.json that is not JSON",
        1,
        vec!["config.json".into(), "not JSON".into()],
        &|ck| Ok(std::fs::write(ck.join("config.json"), "{\"format\":")?),
        None,
    )?);
    cases.push(embed_case(
        "checkpoint of format version 2",
        1,
        vec!["config.json".into(), "newer".into()],
        &|ck| edit_config(ck, &|v| v["format"] = "liploc.checkpoint/2".into()),
        None,
    )?);
    cases.push(embed_case(
        "truncated weights",
        1,
        vec!["model.safetensors".into()],
        &|ck| {
            let p = ck.join("model.safetensors");
            let b = std::fs::read(&p)?;
            Ok(std::fs::write(&p, &b[..b.len() / 2])?)
        },
        None,
    )?);
    {
        // Frames preprocessed at another camera size than the run's.
        let d = case_dir()?;
        let other = d.join("other.mcap");
        let o = Command::new(&pre)
            .args([
                "--dataset",
                "kitti360",
                "--sequence",
                "0",
                "--camera-size",
                "48x24",
                "-q",
            ])
            .arg("--root")
            .arg(w360)
            .arg("--out")
            .arg(&other)
            .output()?;
        anyhow::ensure!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        cases.push(embed_case(
            "frames preprocessed differently from the run's",
            2,
            vec!["other.mcap".into(), "--allow-mismatch".into()],
            &|_| Ok(()),
            Some(other),
        )?);
    }
    cases.push(embed_case(
        "missing frames file",
        1,
        vec!["missing.mcap".into()],
        &|_| Ok(()),
        Some(dir.join("missing.mcap")),
    )?);
    Ok(cases)
}
