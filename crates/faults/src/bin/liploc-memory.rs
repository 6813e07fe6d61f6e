//! `liploc-memory`: peak resident memory of the streaming stages as the frames file grows.

use anyhow::Result;
use clap::Parser;
use liploc_faults::memory;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-memory",
    version,
    about = "Peak memory of liploc-embed, liploc-embed map, liploc-retrieve (and liploc-preprocess) on inputs of growing size",
    after_help = "Examples:\n  liploc-memory --frames work/demo/frames-1.mcap --checkpoint work/demo/run --sizes 1000,10000,50000\n  \
liploc-memory --frames work/demo/frames-1.mcap --checkpoint work/demo/run --large-map 1000000\n\n\
--large-map N: liploc-localize on a synthetic map of N entries stamped with the run's weights (its \
frames' camera images as queries): start-up, per-image latency and peak memory, exact and with the \
saved IVF index (f32 and f16), first run and next."
)]
struct Args {
    /// Folder with the stage binaries.
    #[arg(long, value_name = "DIR", default_value = "target/release")]
    bin: PathBuf,
    /// A frames file whose frames are repeated to each size.
    #[arg(long, value_name = "FILE")]
    frames: PathBuf,
    /// A run trained on frames made like --frames.
    #[arg(long, value_name = "DIR")]
    checkpoint: PathBuf,
    /// Frame counts, smallest first (the smallest is also the query set of retrieve).
    #[arg(long, value_delimiter = ',', default_value = "1000,10000,50000")]
    sizes: Vec<usize>,
    /// A KITTI odometry root whose sequence --kitti-sequence is grown to each size for
    /// liploc-preprocess (left out: preprocess is not measured).
    #[arg(long, value_name = "DIR")]
    kitti_root: Option<PathBuf>,
    /// Measure liploc-localize on a map of this many entries instead (see below).
    #[arg(long, value_name = "N")]
    large_map: Option<usize>,
    /// The sequence of --kitti-root to grow.
    #[arg(long, default_value = "00")]
    kitti_sequence: String,
    /// Scratch folder (grown frames files are removed after use).
    #[arg(long, value_name = "DIR")]
    work: Option<PathBuf>,
}

fn main() -> Result<()> {
    // The small process that starts each measured stage (see memory::peak_of).
    let argv: Vec<std::ffi::OsString> = std::env::args_os().collect();
    if argv.get(1).is_some_and(|a| a == "--measure-child") {
        return memory::launch(&argv[2..]);
    }
    let a = Args::parse();
    let work = a.work.clone().unwrap_or_else(memory::default_work);
    if let Some(n) = a.large_map {
        let runs = liploc_faults::large_map::measure(&a.bin, &a.frames, &a.checkpoint, n, &work)?;
        print!("{}", liploc_faults::large_map::markdown(n, &runs));
        return Ok(());
    }
    let peaks = memory::measure(
        &a.bin,
        &a.frames,
        &a.checkpoint,
        a.kitti_root
            .as_deref()
            .map(|r| (r, a.kitti_sequence.as_str())),
        &a.sizes,
        &work,
    )?;
    print!("{}", memory::markdown(&peaks, &a.sizes));
    Ok(())
}
