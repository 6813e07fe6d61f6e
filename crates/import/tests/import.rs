//! Published weights in the release's layout (a `.pth` state_dict under the release's
//! keys, written here from a small release model) become a run directory: its weights
//! are the file's, tensor for tensor (the same embeddings as the model that wrote them),
//! frames made as the weights expect are embedded, others refused by the setting that
//! differs; weights of another architecture are refused before anything is written.

use burn::tensor::backend::Backend;
use liploc_checkpoint::{load_checkpoint, Checkpoint, BEST_WEIGHTS};
use liploc_core::embeddings::Modality;
use liploc_core::frames::{Frame, FramesMeta, FramesWriter, RangeImage, RgbImage};
use liploc_core::provenance::Provenance;
use liploc_datasets::preprocessing::PreprocessParams;
use liploc_embed::{embed, EmbedOptions};
use liploc_model::weights::{to_pth, NOT_IN_RELEASE};
use liploc_model::{CpuBackend, LipLoc, ModelConfig};
use std::path::Path;
use std::process::Command;

fn release_model() -> (ModelConfig, LipLoc<CpuBackend>) {
    let mut cfg = ModelConfig::release("vit_nano").unwrap();
    cfg.camera_input = [16, 32];
    cfg.lidar_input = [8, 40];
    let device = Default::default();
    CpuBackend::seed(&device, 7);
    let model = LipLoc::<CpuBackend>::new(&cfg, &device);
    (cfg, model)
}

/// Frames made as `liploc-preprocess --camera-size WxH` makes them (patterns, not scans).
fn frames(path: &Path, camera: (u32, u32)) {
    let mut w = FramesWriter::create(path).unwrap();
    for i in 0..6u32 {
        let (cw, ch) = camera;
        w.write_frame(&Frame {
            index: i as u64,
            timestamp_ns: i as u64 * 100_000_000,
            range: RangeImage {
                width: 300,
                height: 32,
                range_m: (0..300 * 32).map(|p| ((p * (i + 3)) % 47) as f32).collect(),
            },
            camera: RgbImage {
                width: cw,
                height: ch,
                data: (0..cw * ch * 3)
                    .map(|p| ((p * (i + 5)) % 251) as u8)
                    .collect(),
            },
            pose: Some(liploc_core::Pose::from_translation_quaternion(
                [0.0, 0.0, 10.0 * i as f64],
                [0.0, 0.0, 0.0, 1.0],
            )),
        })
        .unwrap();
    }
    let preprocessing = PreprocessParams {
        camera_width: camera.0,
        camera_height: camera.1,
        ..PreprocessParams::default()
    }
    .to_json();
    w.finish(FramesMeta {
        format: String::new(),
        dataset: "kitti".into(),
        sequence: "00".into(),
        source_root: "test".into(),
        frame_count: 0,
        frames_without_pose: 0,
        frame_indices: vec![],
        timestamps_ns: vec![],
        preprocessing,
        ground_axes: [0, 2],
        pose_frame: "test".into(),
        shard: None,
        stats: serde_json::Value::Null,
        provenance: Provenance::new("test", "0", serde_json::json!({})),
    })
    .unwrap();
}

fn import(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_liploc-import"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn release_weights_become_a_run_that_embeds_as_the_model_did() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, model) = release_model();
    let pth = dir.path().join("best.pth");
    // The release's layout: its keys only (no logit_scale), as torch.save writes them.
    std::fs::write(
        &pth,
        to_pth::<CpuBackend, _>(&model, &NOT_IN_RELEASE, "best", "{}"),
    )
    .unwrap();
    let run = dir.path().join("run");
    let p = |p: &Path| p.to_str().unwrap().to_string();
    let sizes = [
        "--camera-input-size",
        "32x16",
        "--lidar-input-size",
        "40x8",
        "--camera-size",
        "32x16",
    ];
    let mut args = vec![
        p(&pth),
        "--arch".into(),
        "vit_nano".into(),
        "--out".into(),
        p(&run),
    ];
    args.extend(sizes.iter().map(|s| s.to_string()));
    let o = import(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let device = Default::default();
    let ck = load_checkpoint::<CpuBackend>(&run, BEST_WEIGHTS, &device).unwrap();
    assert_eq!(ck.config.train.model, cfg);
    assert_eq!(ck.config.preprocessing["camera_resize"], "release");
    // The same embeddings as the model the file was written from.
    let original = Checkpoint {
        config: ck.config.clone(),
        model,
        weights_hash: String::new(),
    };
    let good = dir.path().join("good.mcap");
    frames(&good, (32, 16));
    for modality in [Modality::Camera, Modality::Lidar] {
        let opts = EmbedOptions {
            modality,
            batch: 4,
            shard: None,
            allow_mismatch: false,
        };
        let a = embed(&ck, &good, &opts, &device, |_| {}).unwrap();
        let b = embed(&original, &good, &opts, &device, |_| {}).unwrap();
        assert_eq!(a.vectors, b.vectors, "{modality:?}");
        assert!(a.vectors.iter().any(|&v| v != 0.0));
    }
    // Frames made at another camera size are refused, naming the setting.
    let other = dir.path().join("other.mcap");
    frames(&other, (64, 32));
    let opts = EmbedOptions {
        modality: Modality::Camera,
        batch: 4,
        shard: None,
        allow_mismatch: false,
    };
    let e = embed(&ck, &other, &opts, &device, |_| {})
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("other.mcap") && e.contains("camera_") && e.contains("differs"),
        "{e}"
    );

    // Weights of another architecture, or at other input sizes: refused, nothing written.
    for (arch, extra) in [
        ("vit_micro", &sizes[..]),
        ("vit_nano", &["--camera-input-size", "64x32"][..]),
    ] {
        let out = dir.path().join(format!("bad-{arch}-{}", extra.len()));
        let mut args = vec![
            p(&pth),
            "--arch".into(),
            arch.into(),
            "--out".into(),
            p(&out),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        let o = import(&args.iter().map(String::as_str).collect::<Vec<_>>());
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(
            err.contains("best.pth") && err.contains("does not fit"),
            "{err}"
        );
        assert!(!out.exists());
    }
    // An existing directory is not overwritten.
    let o = import(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(o.status.code(), Some(2));
}
