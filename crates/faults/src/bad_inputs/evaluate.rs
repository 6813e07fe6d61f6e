//! Bad inputs of `liploc-evaluate`: Top-K files that do not fit their embeddings, an empty top-K, and outputs that are not reports.

use super::fixtures::rewrite_safetensors;
use super::{Case, Ctx};
use crate::pipeline::args as os;
use anyhow::Result;
use std::path::PathBuf;

pub(super) fn cases(cx: &Ctx) -> Result<Vec<Case>> {
    let p = cx.p;
    let (evaluate, dir) = (p.exe("liploc-evaluate"), cx.dir);
    let (qe, de) = (p.path("q.emb.safetensors"), p.path("d.emb.safetensors"));
    let case_dir = || cx.case_dir();
    let mut cases = Vec::new();
    let topk = p.path("t.topk.safetensors");
    let evaluate_case = |name: &str,
                         code: i32,
                         needles: Vec<String>,
                         topk: PathBuf,
                         query: PathBuf,
                         database: PathBuf,
                         out: Option<PathBuf>|
     -> Result<Case> {
        let d = case_dir()?;
        let out = out.unwrap_or_else(|| d.join("report"));
        Ok(Case {
            name: name.into(),
            stage: "evaluate",
            program: evaluate.clone(),
            args: os(&[
                &"--topk",
                &topk,
                &"--query",
                &query,
                &"--database",
                &database,
                &"--out",
                &out,
                &"-q",
            ]),
            code,
            needles,
            output: out.join("report.json"),
        })
    };
    cases.push(evaluate_case(
        "top-K of other embeddings",
        1,
        vec!["not computed from".into()],
        topk.clone(),
        de.clone(),
        qe.clone(),
        None,
    )?);
    {
        let d = dir.join("k0");
        std::fs::create_dir_all(&d)?;
        let k0 = d.join("k0.topk.safetensors");
        rewrite_safetensors(&topk, &k0, |_, dt, s, _| Some((dt, vec![s[0], 0], vec![])))?;
        cases.push(evaluate_case(
            "top-K with k = 0",
            1,
            vec!["k0.topk.safetensors".into(), "k = 0".into()],
            k0,
            qe.clone(),
            de.clone(),
            None,
        )?);
        let notes = d.join("reports");
        std::fs::create_dir_all(&notes)?;
        std::fs::write(notes.join("notes.txt"), "keep")?;
        cases.push(evaluate_case(
            "--out a folder of notes",
            2,
            vec!["reports".into(), "not a liploc report".into()],
            topk.clone(),
            qe.clone(),
            de.clone(),
            Some(notes),
        )?);
        let table_out = d.join("table.md");
        cases.push(Case {
            name: "table of a file that is not a report".into(),
            stage: "evaluate",
            program: evaluate.clone(),
            args: os(&[&"table", &qe, &"--out", &table_out]),
            code: 1,
            needles: vec!["q.emb.safetensors".into(), "liploc report".into()],
            output: table_out,
        });
    }
    Ok(cases)
}
