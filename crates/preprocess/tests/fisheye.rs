//! KITTI-360 fisheye input through the real binary, on small files in the real layout
//! and formats that the test writes: scans, `image_02`/`image_03` `data_rgb` PNGs,
//! `poses.txt`, and OpenCV YAML calibrations as KITTI-360 ships them.

use liploc_core::frames::FramesReader;
use liploc_fisheye::{release_map, remap_linear_u8, side_by_side, MeiCalibration, RELEASE_SIZE};
use liploc_resize::{resize_rgb8, CameraResize};
use std::path::{Path, PathBuf};
use std::process::Command;

const DRIVE: &str = "2013_05_28_drive_0000_sync";
/// Fisheye images here are 1400 / 5 wide: the mapping is the same at any width.
const SIDE: u32 = 280;

/// KITTI-360's image_02.yaml in its own form, for a 280 x 280 image.
fn yaml(camera: &str) -> String {
    format!(
        "%YAML:1.0\n---\nmodel_type: MEI\ncamera_name: {camera}\nimage_width: 280\nimage_height: 280\n\
         mirror_parameters:\n   xi: 2.2134047507854890e+00\ndistortion_parameters:\n   k1: 1.6798235660113681e-02\n\
         \x20  k2: 1.6548773243373522e+00\n   p1: 4.2223943394772046e-04\n   p2: 4.2462134260997584e-04\n\
         projection_parameters:\n   gamma1: 2.6726441651699942e+02\n   gamma2: 2.6715766700025916e+02\n\
         \x20  u0: 1.4328864702025264e+02\n   v0: 1.4105299661644317e+02\n"
    )
}

fn png(path: &Path, rgb: &[u8], w: u32, h: u32) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    image::save_buffer(path, rgb, w, h, image::ExtendedColorType::Rgb8).unwrap();
}

/// A fisheye image: a disc of `colour` on black, with a brighter quadrant so that the
/// orientation shows.
fn fisheye(colour: [u8; 3], frame: u64) -> Vec<u8> {
    let c = SIDE as f64 / 2.0;
    let mut img = Vec::with_capacity((SIDE * SIDE * 3) as usize);
    for y in 0..SIDE {
        for x in 0..SIDE {
            let (dx, dy) = (x as f64 + 0.5 - c, y as f64 + 0.5 - c);
            let inside = dx.hypot(dy) < c;
            let boost = if dx > 0.0 && dy < 0.0 {
                55
            } else {
                frame as u8 * 10
            };
            for ch in colour {
                img.push(if inside { ch.saturating_add(boost) } else { 0 });
            }
        }
    }
    img
}

fn write_drive(root: &Path, frames: u64) {
    let d3 = root.join(format!("data_3d_raw/{DRIVE}/velodyne_points/data"));
    std::fs::create_dir_all(&d3).unwrap();
    let mut poses = String::new();
    for n in 0..frames {
        let mut scan = Vec::new();
        for k in 0..200 {
            let a = k as f32 * 0.0314;
            for v in [10.0 * a.cos(), 10.0 * a.sin(), -1.0 + 0.01 * k as f32, 0.5] {
                scan.extend_from_slice(&v.to_le_bytes());
            }
        }
        std::fs::write(d3.join(format!("{n:010}.bin")), scan).unwrap();
        png(&left_path(root, n), &fisheye([120, 20, 20], n), SIDE, SIDE);
        png(&right_path(root, n), &fisheye([20, 20, 120], n), SIDE, SIDE);
        poses += &format!("{n} 1 0 0 {} 0 1 0 0 0 0 1 0\n", n as f64 * 2.0);
    }
    let p = root.join(format!("data_poses/{DRIVE}/poses.txt"));
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(p, poses).unwrap();
    let cal = root.join("calibration");
    std::fs::create_dir_all(&cal).unwrap();
    std::fs::write(cal.join("image_02.yaml"), yaml("image_02")).unwrap();
    std::fs::write(cal.join("image_03.yaml"), yaml("image_03")).unwrap();
}

fn left_path(root: &Path, n: u64) -> PathBuf {
    root.join(format!("data_2d_raw/{DRIVE}/image_02/data_rgb/{n:010}.png"))
}

fn right_path(root: &Path, n: u64) -> PathBuf {
    root.join(format!("data_2d_raw/{DRIVE}/image_03/data_rgb/{n:010}.png"))
}

fn preprocess(root: &Path, out: &Path, extra: &[&str]) -> (Option<i32>, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-preprocess"))
        .args([
            "--dataset",
            "kitti360",
            "--root",
            root.to_str().unwrap(),
            "--sequence",
            "0",
        ])
        .args(["--camera-size", "80x40", "--out", out.to_str().unwrap()])
        .args(extra)
        .output()
        .expect("binary runs");
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn decoded(path: &Path) -> Vec<u8> {
    image::open(path).unwrap().to_rgb8().into_raw()
}

#[test]
fn release_mode_writes_the_release_pair_left_camera_first() {
    let dir = tempfile::tempdir().unwrap();
    write_drive(dir.path(), 3);
    let out = dir.path().join("frames.mcap");
    let (code, stderr) = preprocess(dir.path(), &out, &["--camera", "fisheye-release"]);
    assert_eq!(code, Some(0), "{stderr}");
    let reader = FramesReader::open(&out).unwrap();
    let meta = reader.meta();
    assert_eq!(meta.frame_indices, vec![0, 1, 2]);
    assert_eq!(meta.preprocessing["camera"], "fisheye-release");
    // The calibration files travel with the frames, checked.
    let frame = reader.frame(1).unwrap();
    assert_eq!((frame.camera.width, frame.camera.height), (80, 40));
    // The same steps done here by hand: each camera mapped, left beside right, resized.
    let map = release_map(SIDE, RELEASE_SIZE);
    let l = remap_linear_u8(&decoded(&left_path(dir.path(), 1)), SIDE, SIDE, 3, &map);
    let r = remap_linear_u8(&decoded(&right_path(dir.path(), 1)), SIDE, SIDE, 3, &map);
    let (pair, w, h) = side_by_side(&l, 1400, &r, 1400, 1400);
    let want = resize_rgb8(&pair, w, h, 80, 40, CameraResize::Release);
    assert_eq!(frame.camera.data, want);
    // Left half red, right half blue; the bright quadrant (up, right in the fisheye image)
    // lands in each half's upper right.
    let at = |x: u32, y: u32| &frame.camera.data[((y * 80 + x) * 3) as usize..][..3];
    assert!(
        at(20, 20)[0] > 100 && at(20, 20)[2] < 50,
        "{:?}",
        at(20, 20)
    );
    assert!(
        at(60, 20)[2] > 100 && at(60, 20)[0] < 50,
        "{:?}",
        at(60, 20)
    );
    assert!(
        at(30, 10)[0] > at(10, 30)[0] + 30,
        "{:?} {:?}",
        at(30, 10),
        at(10, 30)
    );
}

#[test]
fn calibrated_mode_reads_the_yaml_and_refuses_bad_or_missing_calibration() {
    let dir = tempfile::tempdir().unwrap();
    write_drive(dir.path(), 2);
    let out = dir.path().join("frames.mcap");
    let args = ["--camera", "fisheye-calibrated"];
    let (code, stderr) = preprocess(dir.path(), &out, &args);
    assert_eq!(code, Some(0), "{stderr}");
    let reader = FramesReader::open(&out).unwrap();
    assert_eq!(reader.meta().preprocessing["camera"], "fisheye-calibrated");
    let release = dir.path().join("release.mcap");
    assert_eq!(
        preprocess(dir.path(), &release, &["--camera", "fisheye-release"]).0,
        Some(0)
    );
    // The calibrated images differ from the release's (another lens model).
    let (a, b) = (
        reader.frame(0).unwrap(),
        FramesReader::open(&release).unwrap().frame(0).unwrap(),
    );
    assert_ne!(a.camera.data, b.camera.data);
    std::fs::remove_file(&out).unwrap();

    let cal = dir.path().join("calibration/image_03.yaml");
    let cases: [(&str, String, &[&str]); 3] = [
        (
            "bad number",
            yaml("image_03").replace("2.6726441651699942e+02", "2.67e+02x"),
            &["image_03.yaml", "projection_parameters.gamma1"],
        ),
        (
            "other size",
            yaml("image_03").replace("image_width: 280", "image_width: 1400"),
            &["image_03.yaml", "1400x280", "280x280"],
        ),
        ("not yaml", "xi = 2.2\n".into(), &["image_03.yaml", "%YAML"]),
    ];
    for (what, text, needles) in cases {
        std::fs::write(&cal, text).unwrap();
        let (code, stderr) = preprocess(dir.path(), &out, &args);
        assert_eq!(code, Some(1), "{what}: {stderr}");
        for n in needles {
            assert!(stderr.contains(n), "{what}: '{n}' not in {stderr}");
        }
        assert!(!out.exists(), "{what}: output written");
    }
    std::fs::remove_file(&cal).unwrap();
    let (code, stderr) = preprocess(dir.path(), &out, &args);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains("calibration/image_03.yaml")
            && stderr.contains("fisheye-release needs none"),
        "{stderr}"
    );
    assert!(!out.exists());
    // The release's mapping needs no calibration.
    assert_eq!(
        preprocess(dir.path(), &out, &["--camera", "fisheye-release"]).0,
        Some(0)
    );
}

#[test]
fn a_missing_fisheye_image_is_dropped_or_taken_from_the_frame_before_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    write_drive(dir.path(), 4);
    std::fs::remove_file(right_path(dir.path(), 2)).unwrap();
    let out = dir.path().join("frames.mcap");
    let (code, stderr) = preprocess(dir.path(), &out, &["--camera", "fisheye-release"]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stderr.contains("1 frames dropped for a missing fisheye image (2: image_03)"),
        "{stderr}"
    );
    let reader = FramesReader::open(&out).unwrap();
    assert_eq!(reader.meta().frame_indices, vec![0, 1, 3]);
    assert_eq!(reader.meta().stats["fisheye_frames_dropped"], 1);
    assert_eq!(reader.meta().stats["fisheye_images_from_previous"], 0);
    assert_eq!(
        reader.meta().provenance.parameters["fisheye_gaps"]["dropped"],
        serde_json::json!([[2, ["image_03"]]])
    );
    drop(reader);

    let filled = dir.path().join("filled.mcap");
    let (code, stderr) = preprocess(
        dir.path(),
        &filled,
        &[
            "--camera",
            "fisheye-release",
            "--missing-fisheye",
            "previous",
        ],
    );
    assert_eq!(code, Some(0), "{stderr}");
    assert!(
        stderr.contains("1 fisheye images taken from the frame before (2: image_03)"),
        "{stderr}"
    );
    let reader = FramesReader::open(&filled).unwrap();
    assert_eq!(reader.meta().frame_indices, vec![0, 1, 2, 3]);
    assert_eq!(reader.meta().stats["fisheye_images_from_previous"], 1);
    // Frame 2's right half is frame 1's (the images differ frame to frame), its left half its own.
    let half = |f: &liploc_core::frames::Frame, right: bool| -> Vec<u8> {
        f.camera
            .data
            .chunks(80 * 3)
            .flat_map(|row| {
                if right {
                    row[120..].to_vec()
                } else {
                    row[..120].to_vec()
                }
            })
            .collect()
    };
    let (f1, f2) = (reader.frame(1).unwrap(), reader.frame(2).unwrap());
    assert_eq!(half(&f2, true), half(&f1, true));
    assert_ne!(half(&f2, false), half(&f1, false));

    // Both frames before also missing: the frame is dropped even with `previous`.
    std::fs::remove_file(right_path(dir.path(), 1)).unwrap();
    let (code, stderr) = preprocess(
        dir.path(),
        &dir.path().join("again.mcap"),
        &[
            "--camera",
            "fisheye-release",
            "--missing-fisheye",
            "previous",
            "--strict",
        ],
    );
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains("0000000002.bin") && stderr.contains("no image_03 fisheye image"),
        "{stderr}"
    );
}

#[test]
fn fisheye_is_kitti360_only_and_calibrations_parse_as_written() {
    let dir = tempfile::tempdir().unwrap();
    let (code, stderr) = preprocess(
        dir.path(),
        &dir.path().join("x.mcap"),
        &["--camera", "fisheye-release", "--dataset", "kitti"],
    );
    // clap refuses a repeated --dataset before anything else: a usage error either way.
    assert_eq!(code, Some(2), "{stderr}");
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-preprocess"))
        .args([
            "--dataset",
            "kitti",
            "--root",
            dir.path().to_str().unwrap(),
            "--sequence",
            "00",
        ])
        .args([
            "--camera",
            "fisheye-release",
            "--out",
            dir.path().join("x.mcap").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("KITTI-360's fisheye pair"), "{stderr}");
    let cal = MeiCalibration::parse(Path::new("image_02.yaml"), &yaml("image_02")).unwrap();
    assert_eq!(
        (cal.width, cal.xi, cal.u0),
        (280, 2.213404750785489, 143.28864702025264)
    );
}
