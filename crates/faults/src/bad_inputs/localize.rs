//! Bad inputs of `liploc-embed` and `liploc-localize`: `liploc-embed map` of a missing frames file; `liploc-localize` in a missing map, in embeddings that are not a map, and with a bad --k.

use super::{Case, Ctx};
use crate::pipeline::args as os;
use anyhow::Result;
use std::ffi::OsString;
use std::path::Path;

pub(super) fn cases(cx: &Ctx) -> Result<Vec<Case>> {
    let p = cx.p;
    let case_dir = || cx.case_dir();
    let mut cases = Vec::new();
    {
        let (embed, localize) = (p.exe("liploc-embed"), p.exe("liploc-localize"));
        let (run, queries) = (p.path("run"), p.path("f1.mcap"));
        let d = case_dir()?;
        let map = d.join("town.map.safetensors");
        let missing = d.join("missing.mcap");
        cases.push(Case {
            name: "map of a missing frames file".into(),
            stage: "embed-map",
            program: embed.clone(),
            args: os(&[
                &"map",
                &"--checkpoint",
                &run,
                &"--frames",
                &missing,
                &"--out",
                &map,
            ]),
            code: 1,
            needles: vec!["missing.mcap".into()],
            output: map,
        });
        let loc = d.join("loc");
        let localize_in = |name: &str, map: &Path, extra: &[&str], code, needles: Vec<String>| {
            let mut args = os(&[&"--checkpoint", &run, &"--map", &map, &"--frames", &queries]);
            args.extend(os(&[&"--out", &loc]));
            args.extend(extra.iter().map(OsString::from));
            Case {
                name: name.into(),
                stage: "localize",
                program: localize.clone(),
                args,
                code,
                needles,
                output: loc.clone(),
            }
        };
        let no_map = d.join("no.map.safetensors");
        cases.push(localize_in(
            "localize in a missing map",
            &no_map,
            &[],
            1,
            vec!["no.map.safetensors".into()],
        ));
        cases.push(localize_in(
            "localize in embeddings given as the map",
            &p.path("d.emb.safetensors"),
            &[],
            1,
            vec!["d.emb.safetensors".into(), "liploc.map".into()],
        ));
        cases.push(localize_in(
            "localize with --k 0",
            &p.path("town.map.safetensors"),
            &["--k", "0"],
            2,
            vec!["--k".into()],
        ));
    }
    Ok(cases)
}
