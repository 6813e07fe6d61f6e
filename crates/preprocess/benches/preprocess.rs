//! Preprocess throughput on the real KITTI raw fixture, next to its two limits measured
//! in the same run: reading the files only (I/O) and the range projection only.
//! Run with `cargo bench -p liploc-preprocess`.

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
}
