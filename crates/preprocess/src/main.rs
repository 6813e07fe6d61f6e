//! `liploc-preprocess`: one sequence of a dataset -> one frames MCAP.

use anyhow::{bail, Context};
use clap::Parser;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use liploc_core::frames::FramesReader;
use liploc_datasets::{open_sequence, DatasetKind};
use liploc_lidar::{render_u8, EmptyPixel, ProjectionParams};
use liploc_preprocess::{run, PreprocessParams, Selection};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-preprocess",
    version,
    about = "Convert one dataset sequence into a frames MCAP (range image + camera image + pose per frame)",
    after_help = "Example:\n  liploc-preprocess --dataset kitti --root /data/kitti --sequence 08 --out frames/kitti-08.mcap\n\n\
Layouts: kitti = sequences/XX/{velodyne,image_2,calib.txt,times.txt} + poses/XX.txt;\n\
semantickitti = the same with sequences/XX/poses.txt; kitti360 = data_3d_raw, data_2d_raw, data_poses;\n\
kitti-raw = <date>/<date>_drive_NNNN_sync/{velodyne_points,image_02,oxts}."
)]
struct Args {
    /// kitti | semantickitti | kitti360 | kitti-raw
    #[arg(long)]
    dataset: DatasetKind,
    /// Dataset root folder.
    #[arg(long)]
    root: PathBuf,
    /// Sequence: 08 (KITTI), 0000 (KITTI-360), 2011_09_26_drive_0001 (KITTI raw).
    #[arg(long)]
    sequence: String,
    /// Output frames file (.mcap); written atomically.
    #[arg(long)]
    out: PathBuf,
    /// Keep only points nearer than this many metres before projection.
    #[arg(long, value_name = "M")]
    distance_threshold: Option<f32>,
    /// Keep the full 64 x 900 range image instead of the 32 x 300 front crop.
    #[arg(long)]
    no_crop: bool,
    /// Camera image size after resizing.
    #[arg(long, value_name = "WxH", default_value = "224x224", value_parser = parse_size)]
    camera_size: (u32, u32),
    /// Half-open range of frame numbers, e.g. 0..1000.
    #[arg(long, value_name = "A..B", value_parser = parse_range)]
    frames: Option<(u64, u64)>,
    /// Shard I of N: frames whose number mod N == I.
    #[arg(long, value_name = "I/N", value_parser = parse_shard)]
    shard: Option<(u32, u32)>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// After writing, read frame 0 (or the first) back and write its range and camera PNGs here.
    #[arg(long, value_name = "DIR")]
    dump_png: Option<PathBuf>,
    /// No progress bar or summary.
    #[arg(short, long)]
    quiet: bool,
}

fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s.split_once('x').ok_or("expected WxH, e.g. 224x224")?;
    let w: u32 = w.parse().map_err(|_| format!("bad width in {s}"))?;
    let h: u32 = h.parse().map_err(|_| format!("bad height in {s}"))?;
    if w == 0 || h == 0 {
        return Err("size must be positive".into());
    }
    Ok((w, h))
}

fn parse_range(s: &str) -> Result<(u64, u64), String> {
    let (a, b) = s.split_once("..").ok_or("expected A..B, e.g. 0..1000")?;
    let a: u64 = a.parse().map_err(|_| format!("bad start in {s}"))?;
    let b: u64 = b.parse().map_err(|_| format!("bad end in {s}"))?;
    if b <= a {
        return Err(format!("empty range {s}"));
    }
    Ok((a, b))
}

fn parse_shard(s: &str) -> Result<(u32, u32), String> {
    let (i, n) = s.split_once('/').ok_or("expected I/N, e.g. 0/4")?;
    let i: u32 = i.parse().map_err(|_| format!("bad shard index in {s}"))?;
    let n: u32 = n.parse().map_err(|_| format!("bad shard count in {s}"))?;
    if n == 0 || i >= n {
        return Err(format!("shard {s}: need 0 <= I < N"));
    }
    Ok((i, n))
}

/// Range PNG (release 8-bit rendering, empty = black) and camera PNG of one frame.
fn dump_png(mcap: &Path, dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let reader = FramesReader::open(mcap)?;
    let first = *reader.meta().frame_indices.first().context("no frames")?;
    let frame = reader.frame(first)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let range_png = dir.join(format!("range_{first:06}.png"));
    let camera_png = dir.join(format!("camera_{first:06}.png"));
    let gray = render_u8(&frame.range, EmptyPixel::Zero);
    image::GrayImage::from_raw(frame.range.width, frame.range.height, gray)
        .context("range image size")?
        .save(&range_png)
        .with_context(|| format!("writing {}", range_png.display()))?;
    image::RgbImage::from_raw(frame.camera.width, frame.camera.height, frame.camera.data)
        .context("camera image size")?
        .save(&camera_png)
        .with_context(|| format!("writing {}", camera_png.display()))?;
    Ok(vec![range_png, camera_png])
}

fn main_inner(args: Args) -> anyhow::Result<()> {
    if let Some(n) = args.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()?;
    }
    let started = Instant::now();
    let seq = open_sequence(args.dataset, &args.root, &args.sequence)?;
    let projection = ProjectionParams {
        distance_threshold_m: args.distance_threshold,
        crop: if args.no_crop {
            None
        } else {
            ProjectionParams::default().crop
        },
        ..ProjectionParams::default()
    };
    if let Some(t) = args.distance_threshold {
        if t.is_nan() || t <= 0.0 {
            bail!("--distance-threshold must be positive, got {t}");
        }
    }
    let params = PreprocessParams {
        projection,
        camera_width: args.camera_size.0,
        camera_height: args.camera_size.1,
    };
    let selection = Selection {
        frames: args.frames,
        shard: args.shard,
    };
    let total = selection.apply(&seq).len() as u64;
    let bar = if args.quiet || !std::io::stderr().is_terminal() {
        ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::hidden())
    } else {
        ProgressBar::new(total)
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames {per_sec} eta {eta}")
            .expect("static template"),
    );
    let outcome = run(&seq, &params, &selection, &args.out, |done| {
        bar.set_position(done as u64)
    })?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    let m = &outcome.meta;
    let s = &outcome.stats;
    if !args.quiet {
        eprintln!(
            "wrote {}: {} frames ({} without pose) of {} {}, {} points read, {} non-finite dropped, \
             valid pixels {:.3}, {:.1} s ({:.1} frames/s)",
            args.out.display(),
            m.frame_count,
            m.frames_without_pose,
            m.dataset,
            m.sequence,
            s.points,
            s.non_finite_dropped,
            s.valid_pixels as f64 / s.pixels.max(1) as f64,
            secs,
            m.frame_count as f64 / secs
        );
    }
    if let Some(dir) = &args.dump_png {
        for p in dump_png(&args.out, dir)? {
            if !args.quiet {
                eprintln!("wrote {}", p.display());
            }
        }
    }
    Ok(())
}

fn main() {
    let args = Args::parse();
    if let Err(e) = main_inner(args) {
        eprintln!("liploc-preprocess: error: {e:#}");
        std::process::exit(1);
    }
}
