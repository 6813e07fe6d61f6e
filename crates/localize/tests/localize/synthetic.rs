//! End to end on the synthetic world: a model trained on a mapping drive, its LiDAR map,
//! and the camera images of another drive of the same town (another hour, another lane
//! position) given as plain PNG files, localised by the liploc-localize binary. The
//! estimates are checked against the synthetic ground truth, and both outputs are read
//! back by independent readers (serde_json, the mcap crate).

use liploc_core::frames::FramesReader;
use liploc_core::pose::Pose;
use liploc_datasets::{open_sequence, DatasetKind};
use liploc_synth::layout::Layout;
use liploc_synth::town::{Style, TownParams};
use liploc_synth::{generate, SynthConfig};

use crate::common::check_mcap;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

const FRAMES: usize = 90;
const STEP_M: f64 = 2.0;

fn drive(root: &Path, sequence: &str, hour: f64, lane_offset_m: f64, seed: u64) {
    let mut c = SynthConfig::small(root.to_path_buf());
    c.layout = Layout::Kitti360;
    c.sequences = vec![sequence.into()];
    c.frames = FRAMES;
    c.drive.step_m = STEP_M;
    c.drive.lane_offset_m = lane_offset_m;
    c.lighting.time_of_day_h = hour;
    c.seed = seed;
    c.town = TownParams {
        blocks: 3,
        ..TownParams::new(4, Style::Downtown)
    };
    c.drive.route_seed = 2;
    generate(&c, &|| {}).unwrap();
}

fn preprocess(root: &Path, sequence: &str, out: &Path) {
    let seq = open_sequence(DatasetKind::Kitti360, root, sequence).unwrap();
    let params = liploc_preprocess::PreprocessParams {
        camera_width: 128,
        camera_height: 40,
        camera_resize: liploc_preprocess::CameraResize::Antialias,
        ..Default::default()
    };
    liploc_preprocess::run(&seq, &params, &Default::default(), out, |_| {}).unwrap();
}

#[test]
fn png_images_of_another_drive_are_placed_in_the_map_within_20_m() {
    let t = std::time::Instant::now();
    let dir = tempfile::tempdir().unwrap();
    // Two mapping drives (morning and afternoon) and the query drive at noon, 0.8 m to
    // the side.
    let roots = ["synth-a", "synth-b", "synth-query"].map(|n| dir.path().join(n));
    drive(&roots[0], "0000", 9.0, 0.0, 3);
    drive(&roots[1], "0002", 15.0, -0.5, 5);
    drive(&roots[2], "0001", 12.0, 0.8, 4);
    let query_root = &roots[2];
    let map_frames = vec![dir.path().join("a.mcap"), dir.path().join("b.mcap")];
    preprocess(&roots[0], "0", &map_frames[0]);
    preprocess(&roots[1], "2", &map_frames[1]);
    // The query drive's frames: only its ground-truth poses are read from them.
    let query_frames = dir.path().join("query.mcap");
    preprocess(query_root, "1", &query_frames);
    eprintln!("synth + preprocess {:.1} s", t.elapsed().as_secs_f64());

    let mut cfg = liploc_testkit::tiny_config();
    cfg.model = liploc_model::ModelConfig::new("resnet_nano").unwrap();
    cfg.model.camera_input = [40, 128];
    cfg.model.lidar_input = [32, 128];
    // About 35 s on 2 cores; measured 77 of 90 single images within 20 m, 88 fused over 5.
    cfg.epochs = 40;
    cfg.batch_size = 16;
    (cfg.lr_camera, cfg.lr_lidar, cfg.lr_head) = (1e-3, 1e-3, 1e-3);
    let run = dir.path().join("run");
    liploc_testkit::train_run(&cfg, &map_frames, &run);
    eprintln!("+ train {:.1} s", t.elapsed().as_secs_f64());

    let device = Default::default();
    let ck = liploc_embed::load_checkpoint::<liploc_model::CpuBackend>(
        &run,
        "model.safetensors",
        &device,
    )
    .unwrap();
    let map_path = dir.path().join("town.map.safetensors");
    liploc_embed::map_to_file(
        &ck,
        &map_frames,
        liploc_embed::MapOptions {
            batch: 32,
            shard: None,
        },
        &device,
        |_| {},
        &map_path,
    )
    .unwrap();
    let map = liploc_core::map::Map::read(&map_path).unwrap();

    // The query drive's camera images exactly as the dataset holds them (PNG files).
    let images: PathBuf =
        query_root.join("data_2d_raw/2013_05_28_drive_0001_sync/image_00/data_rect");
    assert!(images.is_dir(), "{}", images.display());
    let localize = |out: &Path, length: &str| {
        let status = Command::new(env!("CARGO_BIN_EXE_liploc-localize"))
            .args(["--checkpoint".as_ref(), run.as_os_str()])
            .args(["--map".as_ref(), map_path.as_os_str()])
            .args(["--images".as_ref(), images.as_os_str()])
            .args(["--out".as_ref(), out.as_os_str()])
            .args(["--k", "3", "-q", "--sequence-length", length])
            .status()
            .unwrap();
        assert!(status.success());
    };
    let out = dir.path().join("loc");
    localize(&out, "1");
    eprintln!("+ localize {:.1} s", t.elapsed().as_secs_f64());

    // Ground truth by frame number (the image's file name).
    let truth: BTreeMap<u64, Pose> = FramesReader::open(&query_frames)
        .unwrap()
        .iter()
        .map(|f| {
            let f = f.unwrap();
            (f.index, f.pose.unwrap())
        })
        .collect();
    let text = std::fs::read_to_string(out.join("poses.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), FRAMES);
    let mut errors = Vec::new();
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l["query"], i);
        let name = l["name"].as_str().unwrap();
        let frame: u64 = name.trim_end_matches(".png").parse().unwrap();
        let est = &l["estimate"];
        assert_eq!(est, &l["candidates"][0]);
        assert_eq!(l["candidates"].as_array().unwrap().len(), 3);
        let drive = est["sequence"].as_str().unwrap();
        assert!(
            drive.ends_with("drive_0000_sync") || drive.ends_with("drive_0002_sync"),
            "{drive}"
        );
        let p: Vec<f64> = est["position"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        // The estimate is the pose of the map frame it names.
        let entry = est["map_entry"].as_u64().unwrap() as usize;
        assert_eq!(map.frames[entry], est["frame"].as_i64().unwrap());
        assert_eq!(map.poses[entry].unwrap().translation().to_vec(), p);
        let g = truth[&frame].translation();
        errors.push(((p[0] - g[0]).powi(2) + (p[1] - g[1]).powi(2)).sqrt());
        assert!(
            l["ground_truth"].is_null(),
            "image files carry no ground truth"
        );
    }
    let within = errors.iter().filter(|&&e| e <= 20.0).count();
    // A random placement on this 180 m route is within 20 m for about a fifth of queries.
    eprintln!(
        "{within} of {} within 20 m; errors {errors:.0?}",
        errors.len()
    );
    // Measured 86 % (seeded training, the same on every thread count); chance is ~20 %.
    assert!(
        within * 4 >= errors.len() * 3,
        "only {within} of {} within 20 m (at least 75 % expected)",
        errors.len()
    );

    check_mcap(&out.join("localization.mcap"), FRAMES, false);

    // Fused over the last 5 images: the same estimate rule, along the map drive.
    let fused = dir.path().join("loc-fused");
    localize(&fused, "5");
    let within_fused = std::fs::read_to_string(fused.join("poses.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|l| {
            let frame: u64 = l["name"]
                .as_str()
                .unwrap()
                .trim_end_matches(".png")
                .parse()
                .unwrap();
            let p = &l["estimate"]["position"];
            let g = truth[&frame].translation();
            let (x, y) = (p[0].as_f64().unwrap(), p[1].as_f64().unwrap());
            ((x - g[0]).powi(2) + (y - g[1]).powi(2)).sqrt() <= 20.0
        })
        .count();
    eprintln!("fused over 5: {within_fused} of {FRAMES} within 20 m");
    // Measured 98 %: fusion must place at least 90 %, and never fewer than one frame does.
    assert!(
        within_fused * 10 >= FRAMES * 9,
        "fused: only {within_fused} of {FRAMES} within 20 m (at least 90 % expected)"
    );
    assert!(
        within_fused >= within,
        "fusion placed fewer images ({within_fused}) than single frames ({within})"
    );
}
