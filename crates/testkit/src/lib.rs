//! Test support for the stage crates (a dev-dependency only; it unwraps freely): small
//! frames files whose pairs are learnable (each place has its own
//! pattern in both modalities), for the tests of the stages after preprocessing.

use liploc_checkpoint::{
    model_bytes, CheckpointConfig, TrainConfig, BEST_WEIGHTS, CHECKPOINT_FORMAT, LAST_WEIGHTS,
};
use liploc_core::frames::{Frame, FramesMeta, FramesWriter, RangeImage, RgbImage};
use liploc_core::provenance::Provenance;
use liploc_core::rng::Rng;
use liploc_core::Pose;
use std::path::{Path, PathBuf};

/// A frames file of `n` places: each frame's camera and range images carry a pattern of
/// its own (so pairs are learnable), poses 10 m apart.
pub fn frames_file(path: &Path, n: usize, seed: u64, crop: bool) {
    let along: Vec<[f64; 3]> = (0..n).map(|i| [0.0, 0.0, 10.0 * i as f64]).collect();
    frames_file_at(path, &along, seed, crop);
}

/// As [`frames_file`], with frame `i` at `positions[i]` (KITTI camera frame: ground x, z).
pub fn frames_file_at(path: &Path, positions: &[[f64; 3]], seed: u64, crop: bool) {
    frames_file_of(path, "00", positions, seed, crop);
}

/// As [`frames_file_at`], for sequence `sequence` (drives of one world told apart).
pub fn frames_file_of(path: &Path, sequence: &str, positions: &[[f64; 3]], seed: u64, crop: bool) {
    let mut w = FramesWriter::create(path).unwrap();
    for (i, &position) in positions.iter().enumerate() {
        let mut rng = Rng::from_parts(&[seed, i as u64]);
        let (a, b) = (rng.range(0.0, std::f64::consts::TAU), rng.range(0.5, 3.0));
        let camera = RgbImage {
            width: 32,
            height: 16,
            data: (0..32 * 16)
                .flat_map(|p| {
                    let (x, y) = ((p % 32) as f64, (p / 32) as f64);
                    let v = ((x * 0.3 * b + a).sin() * (y * 0.2 + a).cos() * 120.0 + 128.0) as u8;
                    [v, 255 - v, (v / 2) + 60]
                })
                .collect(),
        };
        let range = RangeImage {
            width: 40,
            height: 8,
            range_m: (0..40 * 8)
                .map(|p| ((((p % 40) as f64 * 0.3 * b + a).sin() + 1.5) * 10.0) as f32)
                .collect(),
        };
        w.write_frame(&Frame {
            index: i as u64,
            timestamp_ns: i as u64 * 100_000_000,
            range,
            camera,
            pose: Some(Pose::from_translation_quaternion(
                position,
                [0.0, 0.0, 0.0, 1.0],
            )),
        })
        .unwrap();
    }
    w.finish(FramesMeta {
        format: String::new(),
        dataset: "kitti".into(),
        sequence: sequence.into(),
        source_root: "test".into(),
        frame_count: 0,
        frames_without_pose: 0,
        frame_indices: vec![],
        timestamps_ns: vec![],
        // The camera size and rule say how new images are brought to these frames.
        preprocessing: serde_json::json!({
            "crop": crop,
            "camera_width": 32,
            "camera_height": 16,
            "camera_resize": "antialias",
        }),
        ground_axes: [0, 2],
        pose_frame: "test".into(),
        shard: None,
        stats: serde_json::Value::Null,
        provenance: Provenance::new("test", "0", serde_json::json!({})),
    })
    .unwrap();
}

/// The tiny config the stage tests train: vit_nano at 16x32 camera / 8x40 LiDAR input
/// (HxW), batch 8, 2 epochs, one loader thread.
pub fn tiny_config() -> TrainConfig {
    let mut m = liploc_model::ModelConfig::new("vit_nano").expect("known arch");
    m.camera_input = [16, 32];
    m.lidar_input = [8, 40];
    let mut c = TrainConfig::new(m, liploc_model::transforms::InputConfig::release());
    (c.batch_size, c.epochs, c.workers) = (8, 2, 1);
    c
}

/// A run directory for `cfg` on `frames` without training: freshly initialised weights
/// (seeded), the config a run would write. For tests of the stages that read checkpoints.
pub fn untrained_run(cfg: &TrainConfig, frames: &[PathBuf], out: &Path) {
    use burn::tensor::backend::Backend;
    let device = Default::default();
    liploc_model::CpuBackend::seed(&device, cfg.seed);
    let model = liploc_model::LipLoc::<liploc_model::CpuBackend>::new(&cfg.model, &device);
    let bytes = model_bytes(&model, &cfg.model);
    std::fs::create_dir_all(out).unwrap();
    std::fs::write(out.join(BEST_WEIGHTS), &bytes).unwrap();
    std::fs::write(out.join(LAST_WEIGHTS), &bytes).unwrap();
    let reader = liploc_core::frames::FramesReader::open(&frames[0]).unwrap();
    CheckpointConfig {
        format: CHECKPOINT_FORMAT.to_string(),
        tool_version: "test".into(),
        train: cfg.clone(),
        preprocessing: reader.meta().preprocessing.clone(),
        ground_axes: reader.meta().ground_axes,
        inputs: vec![],
        train_files: frames.to_vec(),
        val_files: vec![],
        epoch: 0,
        // Not trained: no validation metric (JSON has no infinity).
        best_metric: 0.0,
        best_metric_name: "val_loss".into(),
        best_epoch: 0,
        model_blake3: liploc_core::provenance::hash_bytes(&bytes),
        data_parallel: None,
        base_run: None,
    }
    .write(out)
    .unwrap();
}

/// Train `cfg` on `frames` into the run directory `out` on the CPU, from scratch.
#[cfg(feature = "train")]
pub fn train_run(cfg: &TrainConfig, frames: &[PathBuf], out: &Path) {
    let data = liploc_train::TrainData {
        train_files: frames.to_vec(),
        val_files: vec![],
    };
    liploc_train::train::<liploc_model::CpuTrainBackend>(
        cfg,
        &data,
        out,
        &liploc_train::InitWeights::default(),
        liploc_train::Start::New,
        &Default::default(),
        &mut liploc_train::Silent,
    )
    .expect("training the test run");
}
