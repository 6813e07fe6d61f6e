//! Bad inputs of `liploc-export`: An unknown output extension and a missing run.

use super::{Case, Ctx};
use crate::pipeline::args as os;
use anyhow::Result;

pub(super) fn cases(cx: &Ctx) -> Result<Vec<Case>> {
    let p = cx.p;
    let (export, run) = (p.exe("liploc-export"), p.path("run"));
    let case_dir = || cx.case_dir();
    let mut cases = Vec::new();
    {
        let d = case_dir()?;
        let out = d.join("best.bin");
        cases.push(Case {
            name: "export to an unknown extension".into(),
            stage: "export",
            program: export.clone(),
            args: os(&[&run, &"--out", &out]),
            code: 2,
            needles: vec!["best.bin".into(), ".pth".into()],
            output: out,
        });
        let out = d.join("best.pth");
        let missing = d.join("no-run");
        cases.push(Case {
            name: "export of a missing run".into(),
            stage: "export",
            program: export.clone(),
            args: os(&[&missing, &"--out", &out]),
            code: 1,
            needles: vec!["no-run".into()],
            output: out,
        });
    }
    Ok(cases)
}
