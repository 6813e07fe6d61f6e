//! `liploc-memory`: peak resident memory of the streaming stages as the frames file grows.

use anyhow::Result;
use clap::Parser;
use liploc_faults::memory;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-memory",
    version,
    about = "Peak memory of liploc-embed, liploc-embed map and liploc-retrieve on frames files of growing size",
    after_help = "Example:\n  liploc-memory --frames work/demo/frames-1.mcap --checkpoint work/demo/run --sizes 1000,10000,50000"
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
    /// Scratch folder (grown frames files are removed after use).
    #[arg(long, value_name = "DIR")]
    work: Option<PathBuf>,
}

fn main() -> Result<()> {
    let a = Args::parse();
    let work = a.work.clone().unwrap_or_else(memory::default_work);
    let peaks = memory::measure(&a.bin, &a.frames, &a.checkpoint, &a.sizes, &work)?;
    print!("{}", memory::markdown(&peaks, &a.sizes));
    Ok(())
}
