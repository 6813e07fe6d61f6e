//! `liploc-preprocess`: one sequence of a dataset -> one frames MCAP.

use anyhow::Context;
use clap::Parser;
use liploc_cli::{one_of, progress_bar, usage, ImageSize, QuietArg, Shard, ThreadsArg};
use liploc_core::frames::FramesReader;
use liploc_core::names::Named;
use liploc_datasets::{open_fisheye, open_sequence, DatasetKind, MissingFisheye};
use liploc_io::atomic::write_atomic;
use liploc_lidar::{render_u8, EmptyPixel, ProjectionParams};
use liploc_preprocess::rosbag::{run_bag, BagOptions, LidarModel};
use liploc_preprocess::{run, CameraInput, CameraResize, PreprocessParams, Selection};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-preprocess",
    version,
    about = "Convert one dataset sequence into a frames MCAP (range image + camera image + pose per frame)",
    after_help = "Examples:\n  liploc-preprocess --dataset kitti --root /data/kitti --sequence 08 --out frames/kitti-08.mcap\n  \
# KITTI-360's two fisheye cameras side by side, mapped as the authors' release maps them\n  \
liploc-preprocess --dataset kitti360 --root /data/kitti360 --sequence 0000 --camera fisheye-release --out frames/0000-fisheye.mcap\n\n\
Layouts: kitti = sequences/XX/{velodyne,image_2,calib.txt,times.txt} + poses/XX.txt;\n\
semantickitti = the same with sequences/XX/poses.txt; kitti360 = data_3d_raw, data_2d_raw, data_poses;\n\
kitti-raw = <date>/<date>_drive_NNNN_sync/{velodyne_points,image_02,oxts}."
)]
struct Args {
    /// Dataset layout of --root, or rosbag for a robot's recording (--bag).
    #[arg(long, value_parser = one_of::<DatasetKind>())]
    dataset: DatasetKind,
    /// Dataset root folder (the KITTI layouts).
    #[arg(long, value_name = "DIR", required_unless_present = "bag")]
    root: Option<PathBuf>,
    /// Sequence: 08 (KITTI), 0000 (KITTI-360), 2011_09_26_drive_0001 (KITTI raw).
    #[arg(long, required_unless_present = "bag")]
    sequence: Option<String>,
    /// --dataset rosbag: the recording, a ROS 2 bag in MCAP storage (a .mcap file, or a
    /// rosbag2 folder with metadata.yaml and its .mcap files).
    #[arg(long, value_name = "PATH", conflicts_with_all = ["root", "sequence"])]
    bag: Option<PathBuf>,
    /// --dataset rosbag: the sensor_msgs/PointCloud2 topic (default: the only one).
    #[arg(long, value_name = "TOPIC", requires = "bag")]
    lidar_topic: Option<String>,
    /// --dataset rosbag: the sensor_msgs/Image or CompressedImage topic (default: the
    /// only one); its CameraInfo is the camera_info topic beside it.
    #[arg(long, value_name = "TOPIC", requires = "bag")]
    camera_topic: Option<String>,
    /// --dataset rosbag: poses from a nav_msgs/Odometry, geometry_msgs/PoseStamped or
    /// PoseWithCovarianceStamped, tf2_msgs/TFMessage (/tf, to --map-frame) or
    /// sensor_msgs/NavSatFix topic (default: the only one; none for no poses).
    #[arg(long, value_name = "TOPIC", requires = "bag")]
    pose_topic: Option<String>,
    /// --dataset rosbag with poses from /tf: the fixed frame the LiDAR's pose is taken in
    /// (default: the root of the LiDAR frame's tree).
    #[arg(long, value_name = "FRAME", requires = "bag")]
    map_frame: Option<String>,
    /// --dataset rosbag: crop the range image to what the camera sees (camera, from its
    /// CameraInfo and the LiDAR -> camera transform on /tf_static: any mounting) or as the
    /// release crops KITTI's (release: the upper half of the rows, the 120 degrees about
    /// the LiDAR's x axis).
    #[arg(long, default_value = "release", value_parser = ["release", "camera"], requires = "bag", conflicts_with = "no_crop")]
    crop: String,
    /// --dataset rosbag with --crop camera: the camera's pose in the LiDAR frame,
    /// X,Y,Z,QX,QY,QZ,QW (metres, unit quaternion; static_transform_publisher's order,
    /// the LiDAR the parent), where the bag's /tf_static does not link the two.
    #[arg(long, value_name = "X,Y,Z,QX,QY,QZ,QW", value_parser = parse_extrinsic, requires = "bag")]
    lidar_to_camera: Option<[f64; 7]>,
    /// --dataset rosbag: a point's row from its elevation angle (elevation, the paper's
    /// projection) or from the ring (beam) field the driver wrote (ring).
    #[arg(long, default_value = "elevation", value_parser = ["elevation", "ring"], requires = "bag")]
    rows_from: String,
    /// --dataset rosbag with NavSatFix poses: the east-north-up origin, LAT,LON,ALT in
    /// degrees and metres (default: the first fix; give two drives the same one to
    /// compare them, as the first drive's frames file records it).
    #[arg(long, value_name = "LAT,LON,ALT", value_parser = parse_origin, requires = "bag")]
    enu_origin: Option<[f64; 3]>,
    /// --dataset rosbag: a scan is paired with the camera image nearest in time when it is
    /// at most this many milliseconds away; other scans are dropped and counted.
    #[arg(long, value_name = "MS", default_value_t = 50.0, requires = "bag")]
    max_dt: f64,
    /// --dataset rosbag: the LiDAR, for the range image's rows and vertical field of view
    /// (hdl64e is KITTI's sensor and the release's projection).
    #[arg(long, default_value = "hdl64e", value_parser = one_of::<LidarModel>(), requires = "bag")]
    lidar_model: LidarModel,
    /// Output frames file (.mcap); written atomically.
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// Keep only points nearer than this many metres before projection.
    #[arg(long, value_name = "M")]
    distance_threshold: Option<f32>,
    /// Keep the full 64 x 900 range image instead of the 32 x 300 front crop.
    #[arg(long)]
    no_crop: bool,
    /// Camera image size after resizing, WxH.
    #[arg(long, value_name = "WxH", default_value = "224x224")]
    camera_size: ImageSize,
    /// How the camera image is resized: release (OpenCV's INTER_LINEAR, byte for byte as
    /// the authors' code; to use or compare with their weights) or antialias (a triangle
    /// filter as wide as the scale).
    #[arg(long, default_value = "release", value_parser = one_of::<CameraResize>())]
    camera_resize: CameraResize,
    /// Which camera (kitti360 only for the fisheye ones): perspective (image_00, or KITTI's
    /// image_2), fisheye-release (image_02 | image_03 side by side, mapped as the authors'
    /// release: ideal equidistant lens, 1400 x 1400 each, no calibration) or
    /// fisheye-calibrated (the same pair through calibration/image_02.yaml and image_03.yaml).
    #[arg(long, default_value = "perspective", value_parser = one_of::<CameraInput>())]
    camera: CameraInput,
    /// Fisheye input: a scan whose image_02 or image_03 image is missing is dropped
    /// (drop), or takes that camera's image of the frame before (previous, as the release
    /// does); either is counted on stderr and in the frames file.
    #[arg(long, default_value = "drop", value_parser = one_of::<MissingFisheye>())]
    missing_fisheye: MissingFisheye,
    /// Half-open range of frame numbers, e.g. 0..1000 (old spelling: --frames).
    #[arg(long, alias = "frames", value_name = "A..B", value_parser = parse_range)]
    frame_range: Option<(u64, u64)>,
    /// Shard I of N: frames whose number mod N == I.
    #[arg(long, value_name = "I/N")]
    shard: Option<Shard>,
    #[command(flatten)]
    threads: ThreadsArg,
    /// Refuse a sequence with a scan that has no camera image or the reverse (default:
    /// such frames are dropped, counted on stderr and in the frames file).
    #[arg(long)]
    strict: bool,
    /// After writing, read frame 0 (or the first) back and write its range and camera PNGs here.
    #[arg(long, value_name = "DIR")]
    dump_png: Option<PathBuf>,
    #[command(flatten)]
    quiet: QuietArg,
}

/// Comma-separated numbers.
fn numbers(s: &str) -> Result<Vec<f64>, String> {
    s.split(',')
        .map(|x| {
            x.trim()
                .parse::<f64>()
                .map_err(|_| format!("bad number {x:?} in {s}"))
        })
        .collect()
}

fn parse_origin(s: &str) -> Result<[f64; 3], String> {
    let v = numbers(s)?;
    match v.as_slice() {
        &[lat, lon, alt] if lat.abs() <= 90.0 && lon.abs() <= 180.0 && alt.is_finite() => {
            Ok([lat, lon, alt])
        }
        _ => Err(format!(
            "expected LAT,LON,ALT (degrees, degrees, metres), got {s}"
        )),
    }
}

fn parse_extrinsic(s: &str) -> Result<[f64; 7], String> {
    let v = numbers(s)?;
    let v: [f64; 7] = v
        .try_into()
        .map_err(|_| format!("expected X,Y,Z,QX,QY,QZ,QW (7 numbers), got {s}"))?;
    let norm = (v[3] * v[3] + v[4] * v[4] + v[5] * v[5] + v[6] * v[6]).sqrt();
    if !v.iter().all(|x| x.is_finite()) || (norm - 1.0).abs() > 1e-3 {
        return Err(format!(
            "the quaternion of {s} is not a unit quaternion (norm {norm})"
        ));
    }
    Ok(v)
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

/// Range PNG (release 8-bit rendering, empty = black) and camera PNG of one frame.
fn dump_png(mcap: &Path, dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let reader = FramesReader::open(mcap)?;
    let first = *reader.meta().frame_indices.first().context("no frames")?;
    let frame = reader.frame(first)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let range_png = dir.join(format!("range_{first:06}.png"));
    let camera_png = dir.join(format!("camera_{first:06}.png"));
    let gray = render_u8(&frame.range, EmptyPixel::Zero);
    let encode = |img: image::DynamicImage| -> anyhow::Result<Vec<u8>> {
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
        Ok(png)
    };
    let range = image::GrayImage::from_raw(frame.range.width, frame.range.height, gray)
        .context("range image size")?;
    let camera =
        image::RgbImage::from_raw(frame.camera.width, frame.camera.height, frame.camera.data)
            .context("camera image size")?;
    // Atomically, like every output.
    write_atomic(&range_png, &encode(range.into())?)?;
    write_atomic(&camera_png, &encode(camera.into())?)?;
    Ok(vec![range_png, camera_png])
}

fn main_inner(args: Args) -> anyhow::Result<()> {
    args.threads.apply()?;
    if let Some(t) = args.distance_threshold {
        if t.is_nan() || t <= 0.0 {
            return Err(usage(format!(
                "--distance-threshold must be positive, got {t}"
            )));
        }
    }
    let camera = args.camera;
    if camera.is_fisheye() && ![DatasetKind::Kitti360, DatasetKind::Rosbag].contains(&args.dataset)
    {
        return Err(usage(format!(
            "--camera {} is KITTI-360's fisheye pair; --dataset {} has none",
            camera.name(),
            args.dataset.name()
        )));
    }
    if (args.dataset == DatasetKind::Rosbag) != args.bag.is_some() {
        return Err(usage(
            "--bag PATH goes with --dataset rosbag, and --dataset rosbag needs --bag (the other datasets take --root and --sequence)",
        ));
    }
    if args.bag.is_some() {
        return main_bag(args);
    }
    let (root, sequence) = (
        args.root
            .clone()
            .expect("clap requires --root without --bag"),
        args.sequence
            .clone()
            .expect("clap requires --sequence without --bag"),
    );
    let started = Instant::now();
    let seq = if camera.is_fisheye() {
        open_fisheye(&root, &sequence, args.missing_fisheye)
    } else {
        open_sequence(args.dataset, &root, &sequence)
    }
    .context("--root")?;
    if args.strict {
        if let Some(e) = seq.unpaired.strict_error() {
            return Err(e.into());
        }
        if let Some((n, cameras)) = seq.fisheye_gaps.as_ref().and_then(|g| g.dropped.first()) {
            return Err(liploc_core::Error::invalid_frame(
                seq.unpaired.scan_dir.join(format!("{n:010}.bin")),
                *n,
                format!("scan has no {} fisheye image (--strict; without it such frames are dropped and counted)", cameras.join(" and ")),
            )
            .into());
        }
    } else if !seq.unpaired.is_empty() && !args.quiet.quiet {
        eprintln!(
            "liploc-preprocess: {} {}: dropped {}",
            seq.kind.name(),
            seq.id,
            seq.unpaired.summary()
        );
    }
    if let Some(g) = seq.fisheye_gaps.as_ref().filter(|g| !g.is_empty()) {
        if !args.quiet.quiet {
            eprintln!(
                "liploc-preprocess: {} {}: {}",
                seq.kind.name(),
                seq.id,
                g.summary()
            );
        }
    }
    let params = params_of(&args, ProjectionParams::default());
    let selection = selection_of(&args);
    let total = selection.apply(&seq).len() as u64;
    let bar = progress_bar(
        Some(total),
        args.quiet.quiet,
        "{bar:40} {pos}/{len} frames {per_sec} eta {eta}",
    );
    let outcome = run(&seq, &params, &selection, &args.out, |done| {
        bar.set_position(done as u64)
    })?;
    bar.finish_and_clear();
    report(&args, &outcome, started)
}

/// The frames' parameters from the flags, over the sensor's `projection`.
fn params_of(args: &Args, projection: ProjectionParams) -> PreprocessParams {
    let projection = ProjectionParams {
        distance_threshold_m: args.distance_threshold,
        crop: if args.no_crop { None } else { projection.crop },
        ..projection
    };
    PreprocessParams {
        projection,
        camera_width: args.camera_size.width as u32,
        camera_height: args.camera_size.height as u32,
        camera_resize: args.camera_resize,
        camera: args.camera,
    }
}

fn selection_of(args: &Args) -> Selection {
    Selection {
        frames: args.frame_range,
        shard: args.shard.map(Shard::pair),
    }
}

/// `--dataset rosbag`: a recording -> frames.
fn main_bag(args: Args) -> anyhow::Result<()> {
    if args.camera.is_fisheye() {
        return Err(usage(
            "--camera fisheye-* is KITTI-360's fisheye pair; a bag's camera is --camera-topic",
        ));
    }
    if !(args.max_dt.is_finite() && args.max_dt >= 0.0) {
        return Err(usage(format!(
            "--max-dt must be a non-negative number of milliseconds, got {}",
            args.max_dt
        )));
    }
    let started = Instant::now();
    let options = BagOptions {
        bag: args.bag.clone().expect("checked"),
        lidar_topic: args.lidar_topic.clone(),
        camera_topic: args.camera_topic.clone(),
        pose_topic: args.pose_topic.clone(),
        map_frame: args.map_frame.clone(),
        max_dt_ns: (args.max_dt * 1e6).round() as i64,
        enu_origin: args.enu_origin,
        crop_to_camera: args.crop == "camera",
        lidar_to_camera: args.lidar_to_camera,
        rows_from_ring: args.rows_from == "ring",
    };
    let params = params_of(&args, args.lidar_model.projection());
    let bar = std::cell::OnceCell::new();
    let quiet = args.quiet.quiet;
    // The first pass has no bar (the frame count is not known yet): say what runs.
    if !quiet && std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        eprintln!(
            "liploc-preprocess: reading {} (stamps and poses, then scans and images)",
            options.bag.display()
        );
    }
    let result = run_bag(
        &options,
        &params,
        &selection_of(&args),
        &args.out,
        |n| {
            let _ = bar.set(progress_bar(
                Some(n as u64),
                quiet,
                "{bar:40} {pos}/{len} frames {per_sec} eta {eta}",
            ));
        },
        |done| {
            if let Some(b) = bar.get() {
                b.set_position(done as u64)
            }
        },
    )
    .with_context(|| format!("--bag {}", options.bag.display()))?;
    if let Some(b) = bar.get() {
        b.finish_and_clear();
    }
    let p = &result.pairing;
    if !quiet {
        eprintln!(
            "liploc-preprocess: {} scans on {}, {} images on {}, poses from {}: {} paired within {} ms \
             (offsets: median {:.1} ms, max {:.1} ms), {} scans without an image dropped, {} frames without a pose",
            p.scans,
            result.lidar_topic,
            p.images,
            result.camera_topic,
            result.pose_topic.as_deref().unwrap_or("no topic"),
            p.paired,
            args.max_dt,
            p.median_abs_offset_ms,
            p.max_abs_offset_ms,
            p.scans_without_image,
            p.frames_without_pose
        );
    }
    report(&args, &result.outcome, started)
}

/// The closing summary, and `--dump-png`.
fn report(
    args: &Args,
    outcome: &liploc_preprocess::Outcome,
    started: Instant,
) -> anyhow::Result<()> {
    let secs = started.elapsed().as_secs_f64();
    let m = &outcome.meta;
    let s = &outcome.stats;
    if !args.quiet.quiet {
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
            if !args.quiet.quiet {
                eprintln!("wrote {}", p.display());
            }
        }
    }
    Ok(())
}

liploc_cli::stage_main!("liploc-preprocess", Args, main_inner);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_range_keeps_its_old_spelling() {
        let base = [
            "liploc-preprocess",
            "--dataset",
            "kitti",
            "--root",
            "r",
            "--sequence",
            "00",
            "--out",
            "o",
        ];
        for flag in ["--frame-range", "--frames"] {
            let a = Args::try_parse_from(base.iter().chain(&[flag, "5..9"])).unwrap();
            assert_eq!(a.frame_range, Some((5, 9)));
        }
        let a = Args::try_parse_from(base.iter().chain(&["--camera-size", "160x64"])).unwrap();
        assert_eq!((a.camera_size.width, a.camera_size.height), (160, 64));
    }
}
