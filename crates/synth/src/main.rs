//! `liploc-synth`: generate synthetic drives in the KITTI or KITTI-360 layout.

use clap::Parser;
use liploc_cli::{one_of, progress_bar, QuietArg, ThreadsArg};
use liploc_core::names::Named;
use liploc_synth::drive::DriveParams;
use liploc_synth::layout::Layout;
use liploc_synth::rosbag::BagCamera;
use liploc_synth::sensors::{LidarParams, Lighting};
use liploc_synth::town::{Palette, Style, TownParams};
use liploc_synth::{generate, SynthConfig};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-synth",
    version,
    about = "Generate a synthetic town and drives through it, written in the KITTI or KITTI-360 layout or as ROS 2 bags",
    after_help = "Examples:\n  \
# a mapping drive at noon, and a later drive 1.5 m to the side in the evening with parked cars changed\n  \
liploc-synth --out data/synth --sequences 00 --frames 800 --town 7 --route-seed 3\n  \
liploc-synth --out data/synth --sequences 01 --frames 800 --town 7 --route-seed 3 \\\n      \
--lane-offset 1.5 --time-of-day 17 --parked-cars-seed 5\n\n\
Sequence k of --sequences drives route (route-seed + k). Same --town and --route-seed: the same\n\
streets in the same order. --reverse drives it backwards on the other side of the road."
)]
struct Args {
    /// Dataset root to write (the chosen layout under it).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// kitti (sequences/XX + poses/XX.txt), kitti360 (data_3d_raw, data_2d_raw, data_poses) or rosbag (a ROS 2 bag per sequence, <out>/<sequence>.mcap).
    #[arg(long, default_value = "kitti", value_parser = one_of::<Layout>())]
    layout: Layout,
    /// Comma-separated sequence names.
    #[arg(long, value_delimiter = ',', default_value = "00")]
    sequences: Vec<String>,
    /// Frames per sequence, one every --step metres (old spelling: --frames).
    #[arg(long, alias = "frames", default_value_t = 200)]
    frame_count: usize,
    /// Kind of town.
    #[arg(long, default_value = "downtown", value_parser = one_of::<Style>())]
    style: Style,
    /// Facade colours.
    #[arg(long, default_value = "mixed", value_parser = one_of::<Palette>())]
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
    /// Drive the route backwards, on the other side of the road.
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
    /// Render without cast shadows.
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
    /// Fraction of frames whose scan is left out (the image stays), as on real drives.
    #[arg(long, default_value_t = 0.0)]
    scan_dropout: f64,
    /// Fraction of frames whose camera image is left out (the scan stays).
    #[arg(long, default_value_t = 0.0)]
    image_dropout: f64,
    /// Also render KITTI-360's two fisheye cameras (image_02 left, image_03 right, MEI
    /// model, 180 degrees) with their calibration files (kitti360 layout).
    #[arg(long)]
    fisheye: bool,
    /// Fisheye image scale (1.0 = KITTI-360's 1400 x 1400).
    #[arg(long, default_value_t = 0.25, value_name = "S")]
    fisheye_scale: f64,
    /// --layout rosbag: how the camera images travel in the bag.
    #[arg(long, default_value = "raw", value_parser = one_of::<BagCamera>())]
    bag_camera: BagCamera,
    #[command(flatten)]
    threads: ThreadsArg,
    #[command(flatten)]
    quiet: QuietArg,
}

fn run(a: Args) -> anyhow::Result<()> {
    a.threads.apply()?;
    let config = SynthConfig {
        out: a.out.clone(),
        layout: a.layout,
        sequences: a.sequences.clone(),
        frames: a.frame_count,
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
        scan_dropout: a.scan_dropout,
        image_dropout: a.image_dropout,
        fisheye_scale: a.fisheye.then_some(a.fisheye_scale),
        bag_camera: a.bag_camera,
    };
    let total = (config.frames * config.sequences.len()) as u64;
    let bar = progress_bar(
        Some(total),
        a.quiet.quiet,
        "{bar:40} {pos}/{len} frames {per_sec} eta {eta}",
    );
    let started = Instant::now();
    let s = generate(&config, &|| bar.inc(1)).inspect_err(|_| bar.abandon())?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    if !a.quiet.quiet {
        eprintln!(
            "wrote {} ({} layout): {} sequences, {} frames, {} LiDAR points, {} objects, {:.1} s ({:.2} frames/s)",
            a.out.display(),
            config.layout.name(),
            config.sequences.len(),
            s.frames,
            s.points,
            s.objects,
            secs,
            s.frames as f64 / secs
        );
    }
    Ok(())
}

liploc_cli::stage_main!("liploc-synth", Args, run);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_count_keeps_its_old_spelling() {
        for flag in ["--frame-count", "--frames"] {
            let a = Args::try_parse_from(["liploc-synth", "--out", "o", flag, "7"]).unwrap();
            assert_eq!(a.frame_count, 7);
        }
    }
}
