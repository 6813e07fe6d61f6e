//! `liploc-memory`: peak resident memory of the streaming stages as the frames file grows.

use anyhow::Result;
use clap::Parser;
use liploc_measure::memory;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-memory",
    version,
    about = "Peak memory of liploc-embed, liploc-embed map, liploc-retrieve (and liploc-preprocess) on inputs of growing size",
    after_help = "Examples:\n  liploc-memory --frames work/demo/frames-1.mcap --checkpoint work/demo/run --sizes 1000,10000,50000\n  \
liploc-memory --frames work/demo/frames-1.mcap --checkpoint work/demo/run --large-map 1000000\n  \
liploc-memory --bag-frames 90,900   (liploc-preprocess on synthetic ROS 2 bags of about 0.2 and 2 GiB)\n\n\
--large-map N: liploc-localize on a synthetic map of N entries stamped with the run's weights (its \
frames' camera images as queries): start-up, per-image latency and peak memory, exact and with the \
saved IVF index (f32 and f16), first run and next."
)]
struct Args {
    /// Folder with the stage binaries.
    #[arg(long, value_name = "DIR", default_value = "target/release")]
    bin: PathBuf,
    /// A frames file whose frames are repeated to each size.
    #[arg(long, value_name = "FILE", required_unless_present = "bag_frames")]
    frames: Option<PathBuf>,
    /// A run trained on frames made like --frames.
    #[arg(long, value_name = "DIR", required_unless_present = "bag_frames")]
    checkpoint: Option<PathBuf>,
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
    /// Measure liploc-preprocess --dataset rosbag instead, on synthetic ROS 2 bags of
    /// these frame counts (about 2.3 MB a frame), smallest first.
    #[arg(long, value_delimiter = ',', value_name = "N,N")]
    bag_frames: Vec<usize>,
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
    if !a.bag_frames.is_empty() {
        let (peaks, bytes) = memory::measure_bags(&a.bin, &a.bag_frames, &work)?;
        for (n, b) in a.bag_frames.iter().zip(bytes) {
            println!(
                "bag of {n} frames: {:.2} GiB",
                b as f64 / (1u64 << 30) as f64
            );
        }
        print!("{}", memory::markdown(&peaks, &a.bag_frames));
        return Ok(());
    }
    let (frames, checkpoint) = (
        a.frames.clone().expect("clap requires --frames"),
        a.checkpoint.clone().expect("clap requires --checkpoint"),
    );
    if let Some(n) = a.large_map {
        let runs = liploc_measure::large_map::measure(&a.bin, &frames, &checkpoint, n, &work)?;
        print!("{}", liploc_measure::large_map::markdown(n, &runs));
        return Ok(());
    }
    let peaks = memory::measure(
        &a.bin,
        &frames,
        &checkpoint,
        a.kitti_root
            .as_deref()
            .map(|r| (r, a.kitti_sequence.as_str())),
        &a.sizes,
        &work,
    )?;
    print!("{}", memory::markdown(&peaks, &a.sizes));
    Ok(())
}
