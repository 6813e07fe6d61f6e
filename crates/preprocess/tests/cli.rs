//! The real binary on the real KITTI raw fixture (three frames, 3..=5, of drive 0001,
//! in `tests/data/kitti-raw-mini`; frame 5 has no OXTS record) and on broken copies of it.

use liploc_core::frames::FramesReader;
use std::path::{Path, PathBuf};
use std::process::Command;

const DRIVE: &str = "2011_09_26_drive_0001";

fn fixture_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/kitti-raw-mini")
}

fn preprocess(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_liploc-preprocess"))
        .args(args)
        .output()
        .expect("binary runs")
}

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.path().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
            let mut perms = std::fs::metadata(&target).unwrap().permissions();
            #[allow(clippy::permissions_set_readonly_false)]
            perms.set_readonly(false);
            std::fs::set_permissions(&target, perms).unwrap();
        }
    }
}

fn writable_fixture() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    copy_tree(&fixture_root(), dir.path());
    dir
}

fn scan_path(root: &Path, i: u32) -> PathBuf {
    root.join(format!(
        "2011_09_26/{DRIVE}_sync/velodyne_points/data/{i:010}.bin"
    ))
}

#[test]
fn real_fixture_converts_with_plausible_content() {
    let out = tempfile::tempdir().unwrap();
    let mcap = out.path().join("raw.mcap");
    let pngs = out.path().join("png");
    let root = fixture_root();
    let o = preprocess(&[
        "--dataset",
        "kitti-raw",
        "--root",
        root.to_str().unwrap(),
        "--sequence",
        DRIVE,
        "--out",
        mcap.to_str().unwrap(),
        "--dump-png",
        pngs.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("3 frames (1 without pose)"), "{stderr}");

    let reader = FramesReader::open(&mcap).unwrap();
    let meta = reader.meta();
    assert_eq!(meta.frame_indices, vec![3, 4, 5]);
    assert_eq!(meta.frames_without_pose, 1);
    // Every point of the three scans was read (file size / 16 bytes).
    let expected_points: u64 = (3..6)
        .map(|i| std::fs::metadata(scan_path(&root, i)).unwrap().len() / 16)
        .sum();
    assert_eq!(meta.stats["points"].as_u64().unwrap(), expected_points);
    assert!(expected_points > 3 * 100_000);
    assert_eq!(meta.stats["non_finite_dropped"].as_u64().unwrap(), 0);
    // Calibration of the day travels as attachments.
    let names: Vec<String> = reader
        .attachments()
        .unwrap()
        .into_iter()
        .map(|a| a.name)
        .collect();
    assert!(
        names.contains(&"calib_velo_to_cam.txt".to_string()),
        "{names:?}"
    );

    let frames: Vec<_> = reader.iter().map(|f| f.unwrap()).collect();
    for f in &frames {
        assert_eq!((f.range.width, f.range.height), (300, 32));
        assert_eq!((f.camera.width, f.camera.height), (224, 224));
        // A 64-beam scan covers most of the front crop; the top rows above +2 deg are empty.
        let valid = f.range.valid_fraction();
        assert!(
            (0.6..0.98).contains(&valid),
            "frame {} valid fraction {valid}",
            f.index
        );
        assert!(f
            .range
            .range_m
            .iter()
            .all(|&r| r == 0.0 || (r > 0.0 && r < 50.0)));
    }
    assert!(frames[2].pose.is_none(), "frame 5 has no OXTS record");
    // By default the camera image is the release's cv2.resize (INTER_LINEAR) of the PNG,
    // byte for byte (the rule itself is tested against OpenCV in crates/resize).
    assert_eq!(meta.preprocessing["camera_resize"], "release");
    let png = root.join(format!(
        "2011_09_26/{DRIVE}_sync/image_02/data/0000000003.png"
    ));
    let decoded = liploc_datasets::read_image(&png).unwrap();
    let expected = liploc_resize::linear_u8(
        &decoded.data,
        3,
        decoded.width as usize,
        decoded.height as usize,
        224,
        224,
    );
    assert!(
        frames[0].camera.data == expected,
        "camera image is not the release's resize"
    );
    // The car drives forward: at urban speed 0.3..2 m per 0.1 s frame, along +x (IMU forward).
    for w in frames[..2].windows(2) {
        let (a, b) = (
            w[0].pose.unwrap().translation(),
            w[1].pose.unwrap().translation(),
        );
        let step = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        assert!((0.3..2.0).contains(&step), "step {step}");
        assert!(b[0] > a[0], "not moving forward: {a:?} -> {b:?}");
    }
    assert!(pngs.join("range_000003.png").is_file() && pngs.join("camera_000003.png").is_file());
}

#[test]
fn options_change_the_output_shape() {
    let out = tempfile::tempdir().unwrap();
    let mcap = out.path().join("full.mcap");
    let root = fixture_root();
    let o = preprocess(&[
        "--dataset",
        "kitti-raw",
        "--root",
        root.to_str().unwrap(),
        "--sequence",
        DRIVE,
        "--out",
        mcap.to_str().unwrap(),
        "--no-crop",
        "--camera-size",
        "64x32",
        "--distance-threshold",
        "30",
        "--frame-range",
        "3..6",
        "--shard",
        "1/2",
        "--threads",
        "1",
        "--camera-resize",
        "antialias",
        "-q",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let reader = FramesReader::open(&mcap).unwrap();
    assert_eq!(reader.meta().preprocessing["camera_resize"], "antialias");
    assert_eq!(reader.meta().frame_indices, vec![3, 5]);
    assert_eq!(reader.meta().shard, Some([1, 2]));
    let f = reader.frame(3).unwrap();
    assert_eq!((f.range.width, f.range.height), (900, 64));
    assert_eq!((f.camera.width, f.camera.height), (64, 32));
    assert!(f.range.range_m.iter().all(|&r| r < 30.0));
    assert_eq!(
        reader.meta().preprocessing["projection"]["distance_threshold_m"],
        30.0
    );
}

fn expect_failure(root: &Path, what: &str, needles: &[&str]) {
    let out = tempfile::tempdir().unwrap();
    let mcap = out.path().join("x.mcap");
    let o = preprocess(&[
        "--dataset",
        "kitti-raw",
        "--root",
        root.to_str().unwrap(),
        "--sequence",
        DRIVE,
        "--out",
        mcap.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{what}: {stderr}");
    for n in needles {
        assert!(stderr.contains(n), "{what}: '{n}' not in: {stderr}");
    }
    let left: Vec<_> = std::fs::read_dir(out.path()).unwrap().collect();
    assert!(left.is_empty(), "{what}: output left behind");
}

#[test]
fn truncated_scan_fails_without_output() {
    let root = writable_fixture();
    let p = scan_path(root.path(), 4);
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 5]).unwrap();
    expect_failure(
        root.path(),
        "truncated",
        &["0000000004.bin", "frame 4", "multiple of 16"],
    );
}

#[test]
fn corrupt_png_fails_without_output() {
    let root = writable_fixture();
    let p = root.path().join(format!(
        "2011_09_26/{DRIVE}_sync/image_02/data/0000000003.png"
    ));
    let mut bytes = std::fs::read(&p).unwrap();
    bytes.truncate(bytes.len() / 3);
    std::fs::write(&p, &bytes).unwrap();
    expect_failure(
        root.path(),
        "corrupt png",
        &["0000000003.png", "frame 3", "PNG"],
    );
}

#[test]
fn a_missing_image_drops_its_frame_or_with_strict_refuses_the_drive() {
    let root = writable_fixture();
    std::fs::remove_file(root.path().join(format!(
        "2011_09_26/{DRIVE}_sync/image_02/data/0000000004.png"
    )))
    .unwrap();
    let out = tempfile::tempdir().unwrap();
    let mcap = out.path().join("x.mcap");
    let args = |strict: bool| {
        let mut v = vec![
            "--dataset".to_string(),
            "kitti-raw".into(),
            "--root".into(),
            root.path().display().to_string(),
            "--sequence".into(),
            DRIVE.into(),
            "--out".into(),
            mcap.display().to_string(),
        ];
        if strict {
            v.push("--strict".into());
        }
        v
    };
    let o = preprocess(&args(true).iter().map(String::as_str).collect::<Vec<_>>());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("0000000004.bin") && stderr.contains("no camera image"),
        "{stderr}"
    );
    assert!(!mcap.exists());
    let o = preprocess(&args(false).iter().map(String::as_str).collect::<Vec<_>>());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(
        stderr.contains("1 scans without a camera image (frames 4)"),
        "{stderr}"
    );
    let reader = FramesReader::open(&mcap).unwrap();
    assert_eq!(reader.meta().frame_indices, vec![3, 5]);
    assert_eq!(reader.meta().stats["scans_without_image"], 1);
    assert_eq!(reader.meta().stats["images_without_scan"], 0);
    assert_eq!(
        reader.meta().provenance.parameters["unpaired"]["scans_without_image"],
        serde_json::json!([4])
    );
}

#[test]
fn a_missing_layout_fails() {
    let root = writable_fixture();
    std::fs::remove_dir_all(root.path().join(format!("2011_09_26/{DRIVE}_sync/oxts"))).unwrap();
    expect_failure(
        root.path(),
        "missing oxts",
        &["not a kitti-raw layout", "oxts/data"],
    );
}

#[test]
fn bad_oxts_record_fails() {
    let root = writable_fixture();
    std::fs::write(
        root.path()
            .join(format!("2011_09_26/{DRIVE}_sync/oxts/data/0000000004.txt")),
        "49.0 8.4 116\n",
    )
    .unwrap();
    expect_failure(root.path(), "bad oxts", &["0000000004.txt", "expected 30"]);
}

#[test]
fn non_finite_points_are_dropped_and_counted() {
    let root = writable_fixture();
    let p = scan_path(root.path(), 3);
    let mut bytes = std::fs::read(&p).unwrap();
    for (k, bad) in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY]
        .iter()
        .enumerate()
    {
        let at = 16 * (100 + k * 1000);
        bytes[at..at + 4].copy_from_slice(&bad.to_le_bytes());
    }
    std::fs::write(&p, &bytes).unwrap();
    let out = tempfile::tempdir().unwrap();
    let mcap = out.path().join("x.mcap");
    let o = preprocess(&[
        "--dataset",
        "kitti-raw",
        "--root",
        root.path().to_str().unwrap(),
        "--sequence",
        DRIVE,
        "--out",
        mcap.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("3 non-finite dropped"), "{stderr}");
    assert_eq!(
        FramesReader::open(&mcap).unwrap().meta().stats["non_finite_dropped"],
        3
    );
}

#[test]
fn usage_errors_exit_2() {
    let o = preprocess(&[
        "--dataset",
        "kitti",
        "--root",
        "/x",
        "--sequence",
        "00",
        "--out",
        "o.mcap",
        "--shard",
        "3/2",
    ]);
    assert_eq!(o.status.code(), Some(2));
    let o = preprocess(&[
        "--dataset",
        "nuscenes",
        "--root",
        "/x",
        "--sequence",
        "00",
        "--out",
        "o.mcap",
    ]);
    assert_eq!(o.status.code(), Some(2));
    // The parser names the value and lists the datasets it knows.
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("nuscenes") && err.contains("kitti360"),
        "{err}"
    );
}

/// A missing dataset root: one line naming the flag, then the folder and what it lacks.
#[test]
fn a_missing_root_names_its_flag_once() {
    let dir = tempfile::tempdir().unwrap();
    let (root, out) = (dir.path().join("kitti"), dir.path().join("f.mcap"));
    let o = preprocess(&[
        "--dataset",
        "kitti",
        "--root",
        root.to_str().unwrap(),
        "--sequence",
        "00",
        "--out",
        out.to_str().unwrap(),
    ]);
    liploc_cli::assert_error(
        &o,
        "liploc-preprocess",
        &format!(
            "--root: {}: not a kitti layout: missing the directory itself",
            root.display()
        ),
    );
    assert!(!out.exists());
}
