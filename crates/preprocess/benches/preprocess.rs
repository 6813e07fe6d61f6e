//! Preprocess throughput on the real KITTI raw fixture, next to its two limits measured
//! in the same run: reading the files only (I/O) and the range projection only; then the
//! same scans with a KITTI-360-sized fisheye pair (two 1400 x 1400 PNGs) per frame, for
//! both fisheye mappings, against the perspective rate of the same run.
//! Run with `cargo bench -p liploc-preprocess`.

use liploc_core::names::Named;
use liploc_datasets::{open_sequence, read_scan, DatasetKind};
use liploc_lidar::project;
use liploc_preprocess::{process_frame, CameraSetup, PreprocessParams};
use rayon::prelude::*;
use std::path::Path;
use std::time::Instant;

fn rate(label: &str, scans: usize, f: impl Fn()) -> f64 {
    f(); // warm the page cache and the code
    let reps = 5;
    let t = Instant::now();
    for _ in 0..reps {
        f();
    }
    let per_s = (scans * reps) as f64 / t.elapsed().as_secs_f64();
    println!("{label:<44} {per_s:>9.1} scans/s");
    per_s
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/kitti-raw-mini");
    let seq =
        open_sequence(DatasetKind::KittiRaw, &root, "2011_09_26_drive_0001").expect("fixture");
    let n = seq.frames.len();
    let params = PreprocessParams::default();
    let scans: Vec<_> = seq
        .frames
        .iter()
        .map(|f| read_scan(&f.scan_path).unwrap())
        .collect();
    println!(
        "{} real KITTI scans ({} points each on average), {} threads",
        n,
        scans.iter().map(|s| s.points.len()).sum::<usize>() / n,
        rayon::current_num_threads()
    );
    let io = rate("read scan + image files only (I/O limit)", n, || {
        seq.frames.par_iter().for_each(|f| {
            std::hint::black_box(std::fs::read(&f.scan_path).unwrap());
            std::hint::black_box(std::fs::read(&f.image_path).unwrap());
        })
    });
    let proj1 = rate("range projection only, 1 thread", n, || {
        for s in &scans {
            std::hint::black_box(project(&s.points, &params.projection));
        }
    });
    let proj = rate("range projection only, all threads", n, || {
        scans.par_iter().for_each(|s| {
            std::hint::black_box(project(&s.points, &params.projection));
        })
    });
    let setup = CameraSetup::new(&seq, &seq.frames[0], params.camera).unwrap();
    let full = rate(
        "full preprocess (read, decode PNG, project, resize)",
        n,
        || {
            seq.frames.par_iter().for_each(|f| {
                std::hint::black_box(process_frame(f, &params, &setup).unwrap());
            })
        },
    );
    println!("ratios: full / I/O = {:.3}, full / projection = {:.3}, projection threads speed-up = {:.2}",
        full / io, full / proj, proj / proj1);
    fisheye(&seq, full);
}

/// The fixture's scans in a KITTI-360 fisheye layout with 1400 x 1400 images of a
/// textured pattern (PNG compresses it about as poorly as a photograph).
fn fisheye(perspective: &liploc_datasets::Sequence, perspective_rate: f64) {
    use liploc_preprocess::CameraInput;
    let dir = tempfile::tempdir().unwrap();
    let drive = "2013_05_28_drive_0000_sync";
    let root = dir.path();
    let mut poses = String::new();
    for (n, f) in perspective.frames.iter().enumerate() {
        let scan = root.join(format!(
            "data_3d_raw/{drive}/velodyne_points/data/{n:010}.bin"
        ));
        std::fs::create_dir_all(scan.parent().unwrap()).unwrap();
        std::fs::copy(&f.scan_path, &scan).unwrap();
        for (k, camera) in ["image_02", "image_03"].iter().enumerate() {
            let mut state = (n * 2 + k + 1) as u32;
            let img = image::RgbImage::from_fn(1400, 1400, |x, y| {
                state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                let noise = (state >> 26) as u8;
                image::Rgb([
                    (x / 5) as u8 ^ noise,
                    (y / 7) as u8,
                    ((x + y) / 11) as u8 ^ noise,
                ])
            });
            let p = root.join(format!("data_2d_raw/{drive}/{camera}/data_rgb/{n:010}.png"));
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            img.save(&p).unwrap();
        }
        poses += &format!("{n} 1 0 0 0 0 1 0 0 0 0 1 0\n");
    }
    std::fs::create_dir_all(root.join("calibration")).unwrap();
    for camera in ["image_02", "image_03"] {
        let cal = match camera {
            "image_02" => liploc_fisheye::kitti360_like_image_02(),
            _ => liploc_fisheye::kitti360_like_image_03(),
        };
        std::fs::write(
            root.join(format!("calibration/{camera}.yaml")),
            cal.to_yaml(),
        )
        .unwrap();
    }
    let pose = root.join(format!("data_poses/{drive}/poses.txt"));
    std::fs::create_dir_all(pose.parent().unwrap()).unwrap();
    std::fs::write(pose, poses).unwrap();
    let seq =
        liploc_datasets::open_fisheye(root, "0", liploc_datasets::MissingFisheye::Drop).unwrap();
    let n = seq.frames.len();
    for camera in [CameraInput::FisheyeRelease, CameraInput::FisheyeCalibrated] {
        let params = PreprocessParams {
            camera,
            ..PreprocessParams::default()
        };
        let started = Instant::now();
        let setup = CameraSetup::new(&seq, &seq.frames[0], camera).unwrap();
        println!(
            "{:<44} {:>9.3} s (once per sequence)",
            format!("{} maps", camera.name()),
            started.elapsed().as_secs_f64()
        );
        let rate = rate(&format!("full preprocess, {}", camera.name()), n, || {
            seq.frames.par_iter().for_each(|f| {
                std::hint::black_box(process_frame(f, &params, &setup).unwrap());
            })
        });
        println!(
            "ratio: {} / perspective = {:.3}",
            camera.name(),
            rate / perspective_rate
        );
    }
}
