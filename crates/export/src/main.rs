//! `liploc-export`: a run's weights as the release's PyTorch model expects them.
//!
//! The output has exactly the release's `state_dict` keys (our `logit_scale` is left out),
//! so `model.load_state_dict(torch.load("best.pth"))` works with the default strict
//! check; `.safetensors` loads with `safetensors.torch.load_file`. Provenance (run config,
//! source weights hash, tool version) goes into the safetensors metadata, or into the
//! archive record `<stem>/liploc.json` of a `.pth`.

use anyhow::Context;
use clap::builder::PossibleValuesParser;
use clap::Parser;
use liploc_checkpoint::{load_checkpoint, BEST_WEIGHTS, WEIGHT_FILES};
use liploc_cli::usage;
use liploc_io::atomic::write_atomic;
use liploc_model::transforms::CameraNormalise;
use liploc_model::weights::{to_pth, to_safetensors, NOT_IN_RELEASE};
use liploc_model::CpuBackend;
use std::collections::HashMap;
use std::path::PathBuf;

const FORMAT: &str = "liploc.release-weights/1";

#[derive(Parser, Debug)]
#[command(
    name = "liploc-export",
    version,
    about = "Write a run's weights under the release's state_dict keys (.pth or .safetensors)",
    after_help = "Examples:\n  \
liploc-export runs/exp_large --out best.pth\n  \
liploc-export runs/exp_large --weights last.safetensors --out last.safetensors"
)]
struct Args {
    /// A run directory written by liploc-train.
    #[arg(value_name = "RUN_DIR")]
    run: PathBuf,
    /// Output file; the extension picks the format (.pth or .safetensors).
    #[arg(long)]
    out: PathBuf,
    /// Which weights of the run: model.safetensors (best) or last.safetensors.
    #[arg(long, default_value = BEST_WEIGHTS, value_parser = PossibleValuesParser::new(WEIGHT_FILES))]
    weights: String,
}

fn run(a: Args) -> anyhow::Result<()> {
    let ext = a.out.extension().and_then(|e| e.to_str()).unwrap_or("");
    if !matches!(ext, "pth" | "pt" | "safetensors") {
        return Err(usage(format!(
            "{}: the extension must be .pth, .pt or .safetensors",
            a.out.display()
        )));
    }
    let ckpt = load_checkpoint::<CpuBackend>(&a.run, &a.weights, &Default::default())
        .context("RUN_DIR")?;
    // A setting the release's class lacks is said, and recorded.
    let model = &ckpt.config.train.model;
    let mut differences = model.release_differences();
    if ckpt.config.train.input.camera_normalise == CameraNormalise::PerImage {
        differences.push(
            "camera images standardised per image: the release normalises them by ImageNet's \
             mean and std, so its embeddings of these weights differ"
                .into(),
        );
    }
    let loads = if model.release_has_keys() {
        "loads these weights, but"
    } else {
        "cannot load these weights strict"
    };
    for d in &differences {
        eprintln!("liploc-export: note: the release's PyTorch class {loads}: {d}");
    }
    let provenance = serde_json::json!({
        "release_differences": differences,
        "release_has_keys": model.release_has_keys(),
        "format": FORMAT,
        "tool": "liploc-export",
        "tool_version": env!("CARGO_PKG_VERSION"),
        "source": a.run.join(&a.weights),
        "source_blake3": ckpt.weights_hash,
        "arch": ckpt.config.train.model.arch,
        "model": ckpt.config.train.model,
    });
    let bytes = if ext == "safetensors" {
        let meta: HashMap<String, String> = [
            ("format", FORMAT.to_string()),
            ("arch", ckpt.config.train.model.arch.clone()),
            ("liploc", provenance.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        to_safetensors::<CpuBackend, _>(&ckpt.model, &NOT_IN_RELEASE, meta)
    } else {
        let stem = a
            .out
            .file_stem()
            .and_then(|s| s.to_str())
            .filter(|s| {
                s.chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
            })
            .unwrap_or("archive");
        to_pth::<CpuBackend, _>(
            &ckpt.model,
            &NOT_IN_RELEASE,
            stem,
            &serde_json::to_string_pretty(&provenance)?,
        )
    };
    write_atomic(&a.out, &bytes).with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!(
        "liploc-export: {} ({}, {} bytes)",
        a.out.display(),
        ckpt.config.train.model.arch,
        bytes.len()
    );
    Ok(())
}

liploc_cli::stage_main!("liploc-export", Args, run);
