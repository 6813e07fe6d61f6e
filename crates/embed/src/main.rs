//! `liploc-embed`: embeddings of a frames file, or `liploc-embed merge` of shards.

use anyhow::Context;
use clap::builder::PossibleValuesParser;
use clap::{Parser, Subcommand};
use liploc_checkpoint::{BEST_WEIGHTS, WEIGHT_FILES};
use liploc_cli::{one_of, progress_bar, usage, Device, QuietArg, Shard, ThreadsArg};
use liploc_core::embeddings::{Embeddings, Modality};
use liploc_core::names::Named;
use liploc_embed::{embed_to_file, load_checkpoint, EmbedOptions, Ensemble, Written};
use liploc_model::device::{check_cuda, on_backend, BackendTask};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-embed",
    version,
    about = "Embed one modality of a frames file with a trained checkpoint",
    after_help = "Examples:\n  \
liploc-embed --checkpoint runs/exp_large --frames frames/kitti-08.mcap --modality lidar --out emb/08.lidar.emb.safetensors\n  \
liploc-embed merge --out emb/08.lidar.emb.safetensors emb/08.lidar.0.safetensors emb/08.lidar.1.safetensors\n  \
liploc-embed map --checkpoint runs/demo --frames frames/0.mcap frames/2.mcap --out maps/town.map.safetensors\n  \
liploc-embed map --shard 0/4 ... --out maps/town.0.map.safetensors    (then liploc-embed merge --out maps/town.map.safetensors maps/town.*.map.safetensors)",
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    embed: EmbedArgs,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Merge shards (from --shard I/N runs): embeddings of one sequence and modality, or
    /// maps of the same drives (liploc-embed map --shard).
    Merge(MergeArgs),
    /// A LiDAR map (liploc.map/1) of mapping drives, with full poses, for liploc-localize.
    Map(MapArgs),
}

#[derive(clap::Args, Debug)]
struct MapArgs {
    /// Run directory written by liploc-train.
    #[arg(long, value_name = "RUN_DIR")]
    checkpoint: PathBuf,
    /// Frames files of the mapping drives (each keeps its drive in the map).
    #[arg(long, num_args = 1.., required = true, value_name = "FILE")]
    frames: Vec<PathBuf>,
    /// Map file to write (liploc.map/1 safetensors); written atomically.
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// Which weights of the run: model.safetensors (best) or last.safetensors.
    #[arg(long, default_value = BEST_WEIGHTS, value_parser = PossibleValuesParser::new(WEIGHT_FILES))]
    weights: String,
    /// Frames per forward pass.
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u32).range(1..))]
    batch: u32,
    /// Shard I of N of every drive (frame number mod N == I); `liploc-embed merge` joins
    /// the shards' maps into the map.
    #[arg(long, value_name = "I/N")]
    shard: Option<Shard>,
    #[command(flatten)]
    threads: ThreadsArg,
    #[command(flatten)]
    quiet: QuietArg,
}

#[derive(clap::Args, Debug)]
struct EmbedArgs {
    /// Run directory written by liploc-train; given more than once, an ensemble: each
    /// frame's normalised embeddings of every run side by side, scaled by 1/sqrt(K), so
    /// that similarities are the mean of the runs' (embed queries and database alike).
    #[arg(long, required = true, value_name = "RUN_DIR", num_args = 1)]
    checkpoint: Vec<PathBuf>,
    /// Frames file to embed (liploc.frames MCAP).
    #[arg(long, required = true, value_name = "FILE")]
    frames: Option<PathBuf>,
    /// Which encoder: the camera images or the LiDAR range images.
    #[arg(long, required = true, value_parser = one_of::<Modality>())]
    modality: Option<Modality>,
    /// Output embeddings file (liploc.embeddings/1 safetensors); written atomically.
    #[arg(long, required = true, value_name = "FILE")]
    out: Option<PathBuf>,
    /// Frames per forward pass.
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u32).range(1..))]
    batch: u32,
    /// Which weights of the run: model.safetensors (best) or last.safetensors.
    #[arg(long, default_value = BEST_WEIGHTS, value_parser = PossibleValuesParser::new(WEIGHT_FILES))]
    weights: String,
    /// Shard I of N (frame number mod N == I); merge the shards afterwards.
    #[arg(long, value_name = "I/N")]
    shard: Option<Shard>,
    /// Embed frames preprocessed differently from the training frames (recorded).
    #[arg(long)]
    allow_mismatch: bool,
    /// Where the model runs: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu", value_name = "DEVICE")]
    device: Device,
    #[command(flatten)]
    threads: ThreadsArg,
    #[command(flatten)]
    quiet: QuietArg,
}

#[derive(clap::Args, Debug)]
struct MergeArgs {
    /// Merged embeddings file; written atomically.
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// The shard files, in any order.
    #[arg(required = true, value_name = "SHARD")]
    shards: Vec<PathBuf>,
    #[command(flatten)]
    quiet: QuietArg,
}

/// The required arguments of the embedding mode (clap enforces them when no subcommand
/// is given).
struct Request {
    checkpoints: Vec<PathBuf>,
    frames: PathBuf,
    modality: Modality,
    out: PathBuf,
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Some(Command::Merge(m)) => merge(m),
        Some(Command::Map(m)) => make_map(m),
        None => {
            let a = cli.embed;
            let r = match (a.checkpoint.is_empty(), &a.frames, a.modality, &a.out) {
                (false, Some(f), Some(m), Some(o)) => Request {
                    checkpoints: a.checkpoint.clone(),
                    frames: f.clone(),
                    modality: m,
                    out: o.clone(),
                },
                _ => {
                    return Err(usage(
                        "--checkpoint, --frames, --modality and --out are required",
                    ))
                }
            };
            run_embed(&a, &r)
        }
    }
}

fn run_embed(a: &EmbedArgs, r: &Request) -> anyhow::Result<()> {
    a.threads.apply()?;
    if let Device::Cuda(index) = a.device {
        check_cuda(index, "liploc-embed").map_err(anyhow::Error::msg)?;
    }
    let started = Instant::now();
    // With a shard, only its frames are embedded: the bar counts those.
    let reader = liploc_core::frames::FramesReader::open(&r.frames).context("--frames")?;
    let total = liploc_embed::frames_to_embed(&reader, a.shard.map(Shard::pair)) as u64;
    let bar = progress_bar(
        Some(total),
        a.quiet.quiet,
        "{bar:40} {pos}/{len} frames {per_sec}",
    );
    let progress = |d: usize| bar.set_position(d as u64);
    let w = on_backend(a.device.cuda_index(), Embed { a, r, progress })?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    if !a.quiet.quiet {
        eprintln!(
            "wrote {}: {} {} embeddings ({}-d) of {} {}, {} without pose, {:.1} s ({:.1} frames/s)",
            r.out.display(),
            w.rows,
            r.modality.name(),
            w.header.dim,
            w.header.dataset,
            w.header.sequence,
            w.without_pose,
            secs,
            w.rows as f64 / secs
        );
    }
    Ok(())
}

fn embed_on<B: burn::tensor::backend::Backend>(
    a: &EmbedArgs,
    r: &Request,
    device: &B::Device,
    progress: impl FnMut(usize),
) -> anyhow::Result<Written> {
    let cks = r
        .checkpoints
        .iter()
        .map(|run| load_checkpoint::<B>(run, &a.weights, device).context("--checkpoint"))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let models = Ensemble::new(r.checkpoints.iter().cloned().zip(&cks).collect())?;
    let opts = EmbedOptions {
        modality: r.modality,
        batch: a.batch as usize,
        shard: a.shard.map(Shard::pair),
        allow_mismatch: a.allow_mismatch,
    };
    // Errors name their file (the frames, the checkpoint or the output).
    Ok(embed_to_file(
        &models, &r.frames, &opts, device, progress, &r.out,
    )?)
}

struct Embed<'a, P> {
    a: &'a EmbedArgs,
    r: &'a Request,
    progress: P,
}

impl<P: FnMut(usize)> BackendTask for Embed<'_, P> {
    type Output = anyhow::Result<Written>;
    fn run<B: burn::tensor::backend::Backend>(self, device: &B::Device) -> Self::Output {
        embed_on::<B>(self.a, self.r, device, self.progress)
    }
}

fn make_map(a: MapArgs) -> anyhow::Result<()> {
    a.threads.apply()?;
    let started = Instant::now();
    let mut total = 0u64;
    for f in &a.frames {
        let reader = liploc_core::frames::FramesReader::open(f)?;
        total += liploc_embed::frames_to_embed(&reader, a.shard.map(Shard::pair)) as u64;
    }
    let bar = progress_bar(
        Some(total),
        a.quiet.quiet,
        "{bar:40} {pos}/{len} frames {per_sec}",
    );
    let device = Default::default();
    let ck = load_checkpoint::<liploc_model::CpuBackend>(&a.checkpoint, &a.weights, &device)?;
    let opts = liploc_embed::MapOptions {
        batch: a.batch as usize,
        shard: a.shard.map(Shard::pair),
    };
    let map = liploc_embed::map_to_file(
        &ck,
        &a.frames,
        opts,
        &device,
        |d| bar.set_position(d as u64),
        &a.out,
    )
    .with_context(|| format!("writing {}", a.out.display()))?;
    bar.finish_and_clear();
    if !a.quiet.quiet {
        eprintln!(
            "wrote {}: {} entries ({}-d) from {} drives, {} without pose, {:.1} s",
            a.out.display(),
            map.entries,
            map.dim,
            map.drives,
            map.without_pose,
            started.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

fn merge(a: MergeArgs) -> anyhow::Result<()> {
    // Shards of a map or of embeddings, told apart by the first shard's format.
    let first = a.shards.first().expect("clap requires one");
    let is_map = match liploc_core::map::Map::read(first) {
        Ok(_) => true,
        // Not a map (another format, or no safetensors at all): embeddings say why.
        Err(liploc_core::Error::Format { .. }) => false,
        Err(e) => return Err(e.into()),
    };
    let (count, what) = if is_map {
        let parts = a
            .shards
            .iter()
            .map(|p| Ok((p.clone(), liploc_core::map::Map::read(p)?)))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let merged = liploc_core::map::Map::merge(parts)?;
        merged.write(&a.out)?;
        (merged.len(), "map entries")
    } else {
        let parts = a
            .shards
            .iter()
            .map(|p| Ok((p.clone(), Embeddings::read(p)?)))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let merged = Embeddings::merge(parts)?;
        merged.write(&a.out)?;
        (merged.len(), "embeddings")
    };
    if !a.quiet.quiet {
        eprintln!(
            "wrote {}: {count} {what} from {} shards",
            a.out.display(),
            a.shards.len()
        );
    }
    Ok(())
}

liploc_cli::stage_main!("liploc-embed", Cli, run);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merge_is_a_subcommand_and_embedding_needs_its_flags() {
        let m = Cli::try_parse_from(["liploc-embed", "merge", "--out", "m.st", "a.st", "b.st"])
            .unwrap();
        assert!(matches!(m.command, Some(Command::Merge(ref a)) if a.shards.len() == 2));
        let e = Cli::try_parse_from([
            "liploc-embed",
            "--checkpoint",
            "run",
            "--frames",
            "f.mcap",
            "--modality",
            "lidar",
            "--out",
            "e.st",
            "--shard",
            "1/4",
        ])
        .unwrap();
        assert!(e.command.is_none());
        assert_eq!(e.embed.shard.map(Shard::pair), Some((1, 4)));
        let missing = Cli::try_parse_from(["liploc-embed", "--frames", "f.mcap"]).unwrap_err();
        assert_eq!(missing.exit_code(), 2);
        assert!(missing.to_string().contains("--checkpoint"), "{missing}");
        // Embedding flags and the subcommand do not mix.
        assert!(
            Cli::try_parse_from(["liploc-embed", "--frames", "f", "merge", "--out", "m", "a"])
                .is_err()
        );
    }
}
