//! `liploc-synth`: generate synthetic drives in the KITTI or KITTI-360 layout.

use clap::Parser;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use liploc_synth::drive::DriveParams;
use liploc_synth::layout::Layout;
use liploc_synth::sensors::{LidarParams, Lighting};
use liploc_synth::town::{Palette, Style, TownParams};
use liploc_synth::{generate, SynthConfig};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-synth",
    version,
    about = "Generate a synthetic town and drives through it, written in the KITTI or KITTI-360 layout",
    after_help = "Examples:\n  \
# a mapping drive at noon, and a later drive 1.5 m to the side in the evening with parked cars changed\n  \
liploc-synth --out data/synth --sequences 00 --frames 800 --town 7 --route-seed 3\n  \
liploc-synth --out data/synth --sequences 01 --frames 800 --town 7 --route-seed 3 \\\n      \
--lane-offset 1.5 --time-of-day 17 --parked-cars-seed 5\n\n\
Sequence k of --sequences drives route (route-seed + k). Same --town and --route-seed: the same\n\
streets in the same order. --reverse drives it backwards on the other side of the road."
)]
struct Args {
    #[arg(long)]
    out: PathBuf,
    /// kitti (sequences/XX + poses/XX.txt) or kitti360 (data_3d_raw, data_2d_raw, data_poses).
    #[arg(long, default_value = "kitti")]
    layout: Layout,
    /// Comma-separated sequence names.
    #[arg(long, value_delimiter = ',', default_value = "00")]
    sequences: Vec<String>,
    /// Frames per sequence (one every --step metres).
    #[arg(long, default_value_t = 200)]
    frames: usize,
    /// downtown | suburb | highway
    #[arg(long, default_value = "downtown")]
    style: Style,
    /// warm | cool | mixed facade colours.
    #[arg(long, default_value = "mixed")]
    palette: Palette,
    /// Building density multiplier.
    #[arg(long, default_value_t = 1.0)]
    density: f64,
    /// Blocks per side of the town grid.
    #[arg(long, default_value_t = 6)]
    blocks: usize,
    /// Seed of sensor noise; also the default of --town and --route-seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Town seed (fixes streets and buildings).
    #[arg(long)]
    town: Option<u64>,
    /// Route seed for the first sequence.
    #[arg(long)]
    route_seed: Option<u64>,
    #[arg(long)]
    reverse: bool,
    /// Lateral offset from the lane centre, metres (positive: right).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    lane_offset: f64,
    /// Metres between frames.
    #[arg(long, default_value_t = 1.0)]
    step: f64,
    /// Hours, 6..18: sun direction, sky and brightness.
    #[arg(long, default_value_t = 12.0)]
    time_of_day: f64,
    #[arg(long)]
    no_shadows: bool,
    /// 0 = the town's parked cars; other values move, add and remove about a third.
    #[arg(long, default_value_t = 0)]
    parked_cars_seed: u64,
    /// Camera image scale (1.0 = 1241 x 376 for KITTI).
    #[arg(long, default_value_t = 0.5)]
    image_scale: f64,
    /// LiDAR azimuth steps per revolution.
    #[arg(long, default_value_t = 2000)]
    azimuth_steps: usize,
    /// First frame number.
    #[arg(long, default_value_t = 0)]
    start_frame: u64,
    /// Fraction of frames without a pose (kitti360 layout).
    #[arg(long, default_value_t = 0.0)]
    pose_dropout: f64,
    #[arg(long)]
    threads: Option<usize>,
    #[arg(short, long)]
    quiet: bool,
}

fn main() {
    let a = Args::parse();
    if let Some(n) = a.threads {
        if let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
        {
            eprintln!("liploc-synth: error: {e}");
            std::process::exit(1);
        }
    }
    let config = SynthConfig {
        out: a.out.clone(),
        layout: a.layout,
        sequences: a.sequences.clone(),
        frames: a.frames,
        seed: a.seed,
        town: TownParams {
            seed: a.town.unwrap_or(a.seed),
            style: a.style,
            palette: a.palette,
            density: a.density,
            blocks: a.blocks,
        },
        drive: DriveParams {
            route_seed: a.route_seed.unwrap_or(a.seed),
            reverse: a.reverse,
            lane_offset_m: a.lane_offset,
            step_m: a.step,
        },
        parked_cars_seed: a.parked_cars_seed,
        lighting: Lighting {
            time_of_day_h: a.time_of_day,
            shadows: !a.no_shadows,
        },
        image_scale: a.image_scale,
        lidar: LidarParams {
            azimuth_steps: a.azimuth_steps,
            ..LidarParams::default()
        },
        start_frame: a.start_frame,
        pose_dropout: a.pose_dropout,
    };
    let total = (config.frames * config.sequences.len()) as u64;
    let bar = if a.quiet || !std::io::stderr().is_terminal() {
        ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::hidden())
    } else {
        ProgressBar::new(total)
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames {per_sec} eta {eta}")
            .expect("static template"),
    );
    let started = Instant::now();
    match generate(&config, &|| bar.inc(1)) {
        Ok(s) => {
            bar.finish_and_clear();
            let secs = started.elapsed().as_secs_f64();
            if !a.quiet {
                eprintln!(
                    "wrote {} ({:?} layout): {} sequences, {} frames, {} LiDAR points, {} objects, {:.1} s ({:.2} frames/s)",
                    a.out.display(),
                    config.layout,
                    config.sequences.len(),
                    s.frames,
                    s.points,
                    s.objects,
                    secs,
                    s.frames as f64 / secs
                );
            }
        }
        Err(e) => {
            bar.abandon();
            eprintln!("liploc-synth: error: {e}");
            std::process::exit(if matches!(e, liploc_core::Error::Usage(_)) {
                2
            } else {
                1
            });
        }
    }
}
