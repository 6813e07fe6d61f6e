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
    // Every setting the document defines is given here: a new one would otherwise run
    // at its real-data value.
    for line in blocks[0].lines().filter(|l| !l.trim().is_empty()) {
        let name = line.split('=').next().unwrap().trim();
        assert!(
            settings.iter().any(|(n, _)| *n == name),
            "the settings block defines {name}, which this test does not set"
        );
    }
    let mut script = String::from("set -euo pipefail\n");
    for (name, value) in &settings {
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
    assert!(
        run.status.success(),
        "the quickstart's commands failed:\n{}",
        String::from_utf8_lossy(&run.stderr)
    );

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
