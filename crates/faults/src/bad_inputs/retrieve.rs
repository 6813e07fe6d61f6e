//! Bad inputs of `liploc-retrieve`: Broken embeddings (dtype, shapes, a missing tensor, other dimension, NaN) and bad arguments.

use super::fixtures::{f64_bytes, rewrite_safetensors};
use super::{Case, Ctx};
use crate::pipeline::args as os;
use anyhow::Result;
use std::ffi::OsString;
use std::path::{Path, PathBuf};

pub(super) fn cases(cx: &Ctx) -> Result<Vec<Case>> {
    let p = cx.p;
    let retrieve = p.exe("liploc-retrieve");
    let case_dir = || cx.case_dir();
    let mut cases = Vec::new();
    let (qe, de) = (p.path("q.emb.safetensors"), p.path("d.emb.safetensors"));
    let retrieve_case = |name: &str,
                         code: i32,
                         needles: Vec<String>,
                         make_db: &dyn Fn(&Path) -> Result<PathBuf>,
                         extra: &[&str]|
     -> Result<Case> {
        let d = case_dir()?;
        let db = make_db(&d)?;
        let out = d.join("t.topk.safetensors");
        let mut args = os(&[&"--query", &qe, &"--database", &db, &"--out", &out, &"-q"]);
        args.extend(extra.iter().map(OsString::from));
        Ok(Case {
            name: name.into(),
            stage: "retrieve",
            program: retrieve.clone(),
            args,
            code,
            needles,
            output: out,
        })
    };
    use safetensors::Dtype;
    cases.push(retrieve_case(
        "embeddings of the wrong dtype (f64)",
        1,
        vec!["db.safetensors".into()],
        &|d| {
            let p = d.join("db.safetensors");
            rewrite_safetensors(&de, &p, |n, dt, s, b| {
                if n == "embeddings" {
                    let v = b
                        .chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64);
                    Some((Dtype::F64, s.to_vec(), f64_bytes(v)))
                } else {
                    Some((dt, s.to_vec(), b.to_vec()))
                }
            })?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(retrieve_case(
        "embeddings with a frame tensor of the wrong shape",
        1,
        vec!["db.safetensors".into(), "shape".into()],
        &|d| {
            let p = d.join("db.safetensors");
            rewrite_safetensors(&de, &p, |n, dt, s, b| {
                if n == "frame" {
                    Some((dt, vec![s[0] - 1], b[..b.len() - 8].to_vec()))
                } else {
                    Some((dt, s.to_vec(), b.to_vec()))
                }
            })?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(retrieve_case(
        "embeddings without the position tensor",
        1,
        vec!["db.safetensors".into(), "position".into()],
        &|d| {
            let p = d.join("db.safetensors");
            rewrite_safetensors(&de, &p, |n, dt, s, b| {
                (n != "position").then(|| (dt, s.to_vec(), b.to_vec()))
            })?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(retrieve_case(
        "query and database of different dimension",
        1,
        vec!["db.safetensors".into(), "-d embeddings".into()],
        &|d| {
            let p = d.join("db.safetensors");
            rewrite_safetensors(&de, &p, |n, dt, s, b| {
                if n == "embeddings" {
                    let half = s[1] / 2;
                    let rows: Vec<u8> = b
                        .chunks_exact(s[1] * 4)
                        .flat_map(|r| r[..half * 4].to_vec())
                        .collect();
                    Some((dt, vec![s[0], half], rows))
                } else {
                    Some((dt, s.to_vec(), b.to_vec()))
                }
            })?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(retrieve_case(
        "NaN in a database embedding",
        1,
        vec!["db.safetensors".into(), "frame".into(), "NaN".into()],
        &|d| {
            let p = d.join("db.safetensors");
            rewrite_safetensors(&de, &p, |n, dt, s, b| {
                let mut b = b.to_vec();
                if n == "embeddings" {
                    b[4 * s[1] * 3..4 * s[1] * 3 + 4].copy_from_slice(&f32::NAN.to_le_bytes());
                }
                Some((dt, s.to_vec(), b))
            })?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(retrieve_case(
        "--k 0",
        2,
        vec!["--k".into()],
        &|_| Ok(de.clone()),
        &["--k", "0"],
    )?);
    cases.push(retrieve_case(
        "a top-K file given as embeddings",
        1,
        vec!["t.topk.safetensors".into(), "liploc.embeddings".into()],
        &|_| Ok(p.path("t.topk.safetensors")),
        &[],
    )?);
    Ok(cases)
}
