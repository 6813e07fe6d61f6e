//! docs/quickstart-kitti.md, run: its `sh` blocks in order, on a synthetic world written in
//! the KITTI odometry layout, with the settings block (the first) replaced by small
//! values. What the document says exists afterwards is checked, so a command that changed
//! or an output that moved fails here.

use crate::binaries::{assert_fresh, bin_dir};
use std::path::Path;
use std::process::Command;

/// The bodies of the document's ```sh blocks, in order.
fn sh_blocks(md: &str) -> Vec<String> {
    let mut blocks = Vec::new();
    let mut current: Option<String> = None;
    for line in md.lines() {
        match (&mut current, line.trim_end()) {
            (None, "```sh") => current = Some(String::new()),
            (Some(body), "```") => {
                blocks.push(std::mem::take(body));
                current = None;
            }
            (Some(body), l) => {
                body.push_str(l);
                body.push('\n');
            }
            (None, _) => {}
        }
    }
    assert!(current.is_none(), "an sh block is not closed");
    blocks
}

/// Run the document's blocks after the first (the settings), with `settings` in its
/// place; the commands' stderr. Every setting the document defines must be given here:
/// a new one would otherwise run at its real-data value.
fn run_blocks(blocks: &[String], settings: &[(&str, String)]) -> String {
    for line in blocks[0].lines().filter(|l| !l.trim().is_empty()) {
        let name = line.split('=').next().unwrap().trim();
        assert!(
            settings.iter().any(|(n, _)| *n == name),
            "the settings block defines {name}, which this test does not set"
        );
    }
    let mut script = String::from("set -euo pipefail\n");
    for (name, value) in settings {
        script += &format!("{name}='{value}'\n");
    }
    script += &blocks[1..].concat();
    let path = format!(
        "{}:{}",
        bin_dir().display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let run = Command::new("bash")
        .arg("-c")
        .arg(&script)
        .env("PATH", path)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr).into_owned();
    assert!(
        run.status.success(),
        "the quickstart's commands failed:\n{stderr}"
    );
    stderr
}

#[test]
fn the_parser_takes_sh_blocks_only() {
    let md = "text\n```sh\na=1\n```\n```shell\nnot run\n```\n```sh\nb\nc\n```\n";
    assert_eq!(sh_blocks(md), vec!["a=1\n", "b\nc\n"]);
}

#[test]
fn the_kitti_quickstart_runs_on_a_synthetic_world_in_the_kitti_layout() {
    assert_fresh(&liploc_faults::STAGE_BINARIES);
    let doc = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/quickstart-kitti.md");
    let blocks = sh_blocks(&std::fs::read_to_string(&doc).unwrap());
    assert!(blocks.len() >= 5, "{} sh blocks", blocks.len());

    let dir = tempfile::tempdir().unwrap();
    let (kitti, work) = (dir.path().join("kitti"), dir.path().join("work"));
    let frames = 40;
    let synth = Command::new(bin_dir().join("liploc-synth"))
        .args([
            "--layout",
            "kitti",
            "--sequences",
            "03,08",
            "--town",
            "3",
            "-q",
        ])
        .args([
            "--frame-count",
            &frames.to_string(),
            "--blocks",
            "2",
            "--out",
        ])
        .arg(&kitti)
        .output()
        .unwrap();
    assert!(
        synth.status.success(),
        "{}",
        String::from_utf8_lossy(&synth.stderr)
    );
    let settings = [
        ("KITTI", kitti.display().to_string()),
        ("WORK", work.display().to_string()),
        ("TRAIN", "03".into()),
        ("TEST", "08".into()),
        ("CAMERA_SIZE", "64x32".into()),
        ("MODEL", "resnet_nano".into()),
        ("CAMERA_INPUT", "64x32".into()),
        ("LIDAR_INPUT", "64x32".into()),
        ("EPOCHS", "2".into()),
    ];
    run_blocks(&blocks, &settings);

    // What the document says each step leaves.
    for f in ["frames/03.mcap", "frames/08.mcap", "run/config.json"] {
        assert!(work.join(f).is_file(), "{f} missing");
    }
    for f in ["model.safetensors", "metrics.jsonl", "loss.svg"] {
        assert!(work.join("run").join(f).is_file(), "run/{f} missing");
    }
    for tag in ["2d3d", "3d2d"] {
        let report = work.join(format!("reports/08.{tag}"));
        for f in ["report.json", "recall.svg", "strip.png"] {
            assert!(report.join(f).is_file(), "reports/08.{tag}/{f} missing");
        }
        let r: serde_json::Value =
            serde_json::from_slice(&std::fs::read(report.join("report.json")).unwrap()).unwrap();
        let d = &r["directions"][0];
        assert_eq!(d["recall"]["queries_evaluated"], frames, "{tag}");
        assert_eq!(d["recall"]["recall"].as_array().unwrap().len(), 25, "{tag}");
    }
    let poses = std::fs::read_to_string(work.join("localization/08/poses.jsonl")).unwrap();
    assert_eq!(poses.lines().count(), frames, "one line per camera image");
    let first: serde_json::Value = serde_json::from_str(poses.lines().next().unwrap()).unwrap();
    assert!(first["error_m"].is_number(), "{first}");
    assert!(work.join("localization/08/localization.mcap").is_file());
}

#[test]
fn the_rosbag_quickstart_runs_on_two_synthetic_bags() {
    assert_fresh(&liploc_faults::STAGE_BINARIES);
    let doc = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/quickstart-rosbag.md");
    let blocks = sh_blocks(&std::fs::read_to_string(&doc).unwrap());
    assert!(blocks.len() >= 5, "{} sh blocks", blocks.len());

    let dir = tempfile::tempdir().unwrap();
    let (bags, work) = (dir.path().join("bags"), dir.path().join("work"));
    let frames = 40;
    // A mapping drive and a later one along the same route, 1.5 m to the side, with
    // other parked cars: the demo's drives, as bags.
    for (name, extra) in [
        ("mapping", &[][..]),
        (
            "later",
            &[
                "--lane-offset",
                "1.5",
                "--parked-cars-seed",
                "5",
                "--seed",
                "2",
            ][..],
        ),
    ] {
        let synth = Command::new(bin_dir().join("liploc-synth"))
            .args([
                "--layout",
                "rosbag",
                "--sequences",
                name,
                "--town",
                "3",
                "--route-seed",
                "4",
                "-q",
            ])
            .args(["--frame-count", &frames.to_string(), "--blocks", "2"])
            .args(extra)
            .arg("--out")
            .arg(&bags)
            .output()
            .unwrap();
        assert!(
            synth.status.success(),
            "{}",
            String::from_utf8_lossy(&synth.stderr)
        );
    }
    let settings = [
        ("MAP_BAG", bags.join("mapping.mcap").display().to_string()),
        ("QUERY_BAG", bags.join("later.mcap").display().to_string()),
        ("WORK", work.display().to_string()),
        ("LIDAR_MODEL", "hdl64e".into()),
        ("POSE_TOPIC", "/tf".into()),
        ("MAP_FRAME", "map".into()),
        ("CAMERA_SIZE", "64x32".into()),
        ("MODEL", "resnet_nano".into()),
        ("CAMERA_INPUT", "64x32".into()),
        ("LIDAR_INPUT", "64x32".into()),
        ("EPOCHS", "2".into()),
    ];
    let stderr = run_blocks(&blocks, &settings);
    assert!(
        stderr.contains(&format!("{frames} paired within 50 ms")),
        "{stderr}"
    );

    for f in [
        "frames/map.mcap",
        "frames/query.mcap",
        "run/model.safetensors",
        "maps/map.map.safetensors",
    ] {
        assert!(work.join(f).is_file(), "{f} missing");
    }
    // One line per image of the later bag, at its stamps (a 20 Hz camera, 7 ms behind
    // the 10 Hz LiDAR's clock, from the synthetic bags' epoch).
    let poses = std::fs::read_to_string(work.join("localization/query/poses.jsonl")).unwrap();
    assert_eq!(poses.lines().count(), 2 * frames - 1);
    for (k, line) in poses.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let stamp = 1_700_000_000_000_000_000u64 + k as u64 * 50_000_000 + 7_000_000;
        assert_eq!(v["timestamp_ns"], stamp, "{line}");
        assert!(v["estimate"].is_object(), "{line}");
    }
    // The layout for playing the output beside the recording reads topics of the two.
    let loc = work.join("localization/query/localization.mcap");
    let mut held: Vec<String> = Vec::new();
    for file in [loc.clone(), bags.join("later.mcap")] {
        held.extend(
            liploc_rosbag::Recording::open(&file)
                .unwrap()
                .topics
                .into_keys(),
        );
    }
    let layout = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../docs/foxglove/localization-beside-bag.json");
    let layout: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(layout).unwrap()).unwrap();
    let mut read = Vec::new();
    for panel in layout["configById"].as_object().unwrap().values() {
        read.extend(panel["imageMode"]["imageTopic"].as_str().map(String::from));
        read.extend(
            panel["topics"]
                .as_object()
                .into_iter()
                .flat_map(|t| t.keys().cloned()),
        );
    }
    assert!(read.len() >= 4, "{read:?}");
    for topic in read {
        assert!(
            held.contains(&topic),
            "the layout reads {topic}; the files hold {held:?}"
        );
    }
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(work.join("reports/2d3d/report.json")).unwrap())
            .unwrap();
    let d = &r["directions"][0];
    assert_eq!(d["recall"]["queries_evaluated"], frames);
    // Both drives' poses are in the town's map frame: every query has map frames
    // within 20 m (a chance level below 1, and a positive one).
    let chance = d["recall"]["chance"][0].as_f64().unwrap();
    assert!(chance > 0.0 && chance < 1.0, "{d}");
}
