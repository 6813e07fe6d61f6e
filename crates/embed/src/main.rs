//! `liploc-embed`: embeddings of a frames file, or `liploc-embed merge` of shards.

use anyhow::Context;
use clap::Parser;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use liploc_core::embeddings::{Embeddings, Modality};
use liploc_embed::{embed, load_checkpoint, EmbedOptions};
use liploc_model::device::{check_cuda, parse_device, DeviceChoice};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-embed",
    version,
    about = "Embed one modality of a frames file with a trained checkpoint",
    after_help = "Examples:\n  \
liploc-embed --checkpoint runs/exp_large --frames frames/kitti-08.mcap --modality lidar --out emb/08.lidar.emb.safetensors\n  \
liploc-embed merge --out emb/08.lidar.emb.safetensors emb/08.lidar.0.safetensors emb/08.lidar.1.safetensors"
)]
struct Args {
    #[arg(long)]
    checkpoint: PathBuf,
    #[arg(long)]
    frames: PathBuf,
    /// camera | lidar
    #[arg(long)]
    modality: Modality,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Which weights of the run: model.safetensors (best) or last.safetensors.
    #[arg(long, default_value = "model.safetensors")]
    weights: String,
    /// Shard I of N (frame number mod N == I); merge the shards afterwards.
    #[arg(long, value_parser = parse_shard)]
    shard: Option<(u32, u32)>,
    /// Embed frames preprocessed differently from the training frames (recorded).
    #[arg(long)]
    allow_mismatch: bool,
    /// cpu | cuda[:N]
    #[arg(long, default_value = "cpu")]
    device: String,
    #[arg(long)]
    threads: Option<usize>,
    #[arg(short, long)]
    quiet: bool,
}

#[derive(Parser, Debug)]
#[command(
    name = "liploc-embed merge",
    about = "Merge embedding shards of one sequence and modality"
)]
struct MergeArgs {
    #[arg(long)]
    out: PathBuf,
    #[arg(required = true)]
    shards: Vec<PathBuf>,
}

fn parse_shard(s: &str) -> Result<(u32, u32), String> {
    let (i, n) = s.split_once('/').ok_or("expected I/N")?;
    let (i, n): (u32, u32) = (
        i.parse().map_err(|_| "bad I")?,
        n.parse().map_err(|_| "bad N")?,
    );
    if n == 0 || i >= n {
        return Err("need 0 <= I < N".into());
    }
    Ok((i, n))
}

fn run(a: Args) -> anyhow::Result<()> {
    if let Some(n) = a.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()?;
    }
    let device = parse_device(&a.device).map_err(anyhow::Error::msg)?;
    if let DeviceChoice::Cuda(index) = device {
        check_cuda(index, "liploc-embed").map_err(anyhow::Error::msg)?;
    }
    let started = Instant::now();
    let total = liploc_core::frames::FramesReader::open(&a.frames)?.len() as u64;
    let bar = if a.quiet || !std::io::stderr().is_terminal() {
        ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::hidden())
    } else {
        ProgressBar::new(total)
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames {per_sec}")
            .expect("static template"),
    );
    let progress = |d: usize| bar.set_position(d as u64);
    let e = match device {
        DeviceChoice::Cpu => {
            embed_on::<liploc_model::CpuBackend>(&a, &Default::default(), progress)?
        }
        DeviceChoice::Cuda(index) => embed_cuda(&a, index, progress)?,
    };
    bar.finish_and_clear();
    e.write(&a.out)
        .with_context(|| format!("writing {}", a.out.display()))?;
    let secs = started.elapsed().as_secs_f64();
    if !a.quiet {
        eprintln!(
            "wrote {}: {} {} embeddings ({}-d) of {} {}, {} without pose, {:.1} s ({:.1} frames/s)",
            a.out.display(),
            e.len(),
            a.modality.name(),
            e.dim,
            e.dataset,
            e.sequence,
            e.positions.iter().filter(|p| p[0].is_nan()).count(),
            secs,
            e.len() as f64 / secs
        );
    }
    Ok(())
}

fn embed_on<B: burn::tensor::backend::Backend>(
    a: &Args,
    device: &B::Device,
    progress: impl FnMut(usize),
) -> anyhow::Result<Embeddings> {
    let ck = load_checkpoint::<B>(&a.checkpoint, &a.weights, device)?;
    let opts = EmbedOptions {
        modality: a.modality,
        batch: a.batch,
        shard: a.shard,
        allow_mismatch: a.allow_mismatch,
    };
    Ok(embed(&ck, &a.frames, &opts, device, progress)?)
}

#[cfg(feature = "cuda")]
fn embed_cuda(a: &Args, index: usize, progress: impl FnMut(usize)) -> anyhow::Result<Embeddings> {
    let device = burn::backend::cuda::CudaDevice::new(index);
    embed_on::<burn::backend::Cuda>(a, &device, progress)
}

#[cfg(not(feature = "cuda"))]
fn embed_cuda(_: &Args, _: usize, _: impl FnMut(usize)) -> anyhow::Result<Embeddings> {
    unreachable!("check_cuda refuses CUDA in a build without it")
}

fn merge(a: MergeArgs) -> anyhow::Result<()> {
    let parts = a
        .shards
        .iter()
        .map(|p| Ok((p.clone(), Embeddings::read(p)?)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let merged = Embeddings::merge(parts)?;
    merged.write(&a.out)?;
    eprintln!(
        "wrote {}: {} embeddings from {} shards",
        a.out.display(),
        merged.len(),
        a.shards.len()
    );
    Ok(())
}

fn main() {
    let argv: Vec<String> = std::env::args().collect();
    let result = if argv.get(1).map(String::as_str) == Some("merge") {
        merge(MergeArgs::parse_from(
            std::iter::once("liploc-embed merge".to_string()).chain(argv[2..].iter().cloned()),
        ))
    } else {
        run(Args::parse())
    };
    if let Err(e) = result {
        eprintln!("liploc-embed: error: {e:#}");
        std::process::exit(1);
    }
}
