//! liploc-export on a test-made run: the release's key set as .pth and .safetensors with
//! the run's values, both loading back (also as `liploc-train --init-release`).

use liploc_model::LipLoc;
use liploc_testkit::{frames_file, tiny_config, train_run};
use liploc_train::{train, InitWeights, Silent, TrainData};
use std::path::Path;

/// Burn's CPU backend has one process-wide RNG (seeded by `train`); tests that train
/// take turns so that runs stay reproducible.
static BACKEND_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// `liploc-export` writes the release's key set (no `logit_scale`) as .pth and
/// .safetensors with the run's values; both load back, including as `--init-release`.
#[test]
fn export_writes_the_release_key_set_and_reads_back_as_init() {
    let _turn = BACKEND_RNG.lock().unwrap_or_else(|e| e.into_inner());
    use liploc_model::weights::{load_from, TensorSource, NOT_IN_RELEASE};
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("f.mcap");
    frames_file(&frames, 16, 6, true);
    let mut cfg = tiny_config();
    cfg.epochs = 1;
    let run_dir = dir.path().join("run");
    train_run(&cfg, std::slice::from_ref(&frames), &run_dir);

    let export = |out: &Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_liploc-export"))
            .arg(&run_dir)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let (pth, st) = (
        dir.path().join("best.pth"),
        dir.path().join("best.safetensors"),
    );
    for out in [&pth, &st] {
        let o = export(out);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let read = |p: &Path| TensorSource::from_bytes(&std::fs::read(p).unwrap()).unwrap();
    let (from_pth, from_st) = (read(&pth), read(&st));
    let ours = read(&run_dir.join("model.safetensors"));
    let mut want: Vec<String> = ours
        .keys()
        .filter(|k| !NOT_IN_RELEASE.contains(&k.as_str()))
        .cloned()
        .collect();
    want.sort();
    for source in [&from_pth, &from_st] {
        let mut keys: Vec<String> = source.keys().cloned().collect();
        keys.sort();
        assert_eq!(keys, want);
    }
    let x = burn::tensor::Tensor::<liploc_model::CpuBackend, 4>::from_data(
        burn::tensor::TensorData::new(
            (0..3 * 16 * 32)
                .map(|i| (i % 17) as f32 / 17.0)
                .collect::<Vec<f32>>(),
            [1, 3, 16, 32],
        ),
        &Default::default(),
    );
    // The camera embedding of `x` by a run directory's best weights.
    let run_embedding = |run: &Path| -> Vec<f32> {
        let ckpt = liploc_checkpoint::load_checkpoint::<liploc_model::CpuBackend>(
            run,
            "model.safetensors",
            &Default::default(),
        )
        .unwrap();
        ckpt.model
            .embed_camera(x.clone(), true)
            .into_data()
            .to_vec()
            .unwrap()
    };
    let reference = run_embedding(&run_dir);
    for source in [&from_pth, &from_st] {
        let fresh = LipLoc::<liploc_model::CpuBackend>::new(&cfg.model, &Default::default());
        let (fresh, report) = load_from(fresh, source, "", "");
        assert!(
            report.fits_release() && !report.is_complete(),
            "{}",
            report.problems()
        );
        // Only logit_scale is missing; the embeddings do not depend on it.
        let e: Vec<f32> = fresh
            .embed_camera(x.clone(), true)
            .into_data()
            .to_vec()
            .unwrap();
        assert_eq!(e, reference);
    }

    // The .pth starts a run as the release's best.pth would: with every learning rate 0,
    // the run's weights are the .pth's, so its embeddings are the exported run's (a run
    // that ignored the init would have fresh random weights).
    let init = InitWeights {
        full: Some(pth.clone()),
        ..Default::default()
    };
    let data = TrainData {
        train_files: vec![frames],
        val_files: vec![],
    };
    let mut frozen = cfg.clone();
    (frozen.lr_camera, frozen.lr_lidar, frozen.lr_head) = (0.0, 0.0, 0.0);
    let again = dir.path().join("again");
    train::<liploc_model::CpuTrainBackend>(
        &frozen,
        &data,
        &again,
        &init,
        liploc_train::Start::New,
        &Default::default(),
        &mut Silent,
    )
    .unwrap();
    assert_eq!(
        run_embedding(&again),
        reference,
        "the run did not start from the exported weights"
    );

    // An unknown extension is refused before anything is written.
    let bad = dir.path().join("best.bin");
    let o = export(&bad);
    // A usage error: exit 2.
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains(".pth"));
    assert!(!bad.exists());
}

/// A run with liploc's own heads and inputs (NetVLAD pooling, batches by drive,
/// multi-positive loss, camera images standardised per image) resumes as an uninterrupted
/// run, embeds, and exports with notes that the release's class cannot load it strict and
/// normalises its camera input otherwise.
#[test]
fn a_netvlad_run_by_drive_resumes_embeds_and_exports_with_a_note() {
    let _turn = BACKEND_RNG.lock().unwrap_or_else(|e| e.into_inner());
    use liploc_model::weights::{load_from, TensorSource};
    use liploc_model::{ModelConfig, Pooling};
    let dir = tempfile::tempdir().unwrap();
    let drives: Vec<_> = (0..2)
        .map(|d| {
            let p = dir.path().join(format!("d{d}.mcap"));
            frames_file(&p, 16, 10 + d, true);
            p
        })
        .collect();
    let mut cfg = tiny_config();
    let mut model = ModelConfig::new("resnet_nano").unwrap();
    (model.camera_input, model.lidar_input) = ([32, 32], [32, 40]);
    model.pooling = Pooling::Netvlad { clusters: 4 };
    cfg.model = model;
    (cfg.batch_drives, cfg.positive_radius_m) = (Some(2), Some(5.0));
    cfg.input.camera_normalise = liploc_model::transforms::CameraNormalise::PerImage;
    let (whole, resumed) = (dir.path().join("whole"), dir.path().join("resumed"));
    let data = TrainData {
        train_files: drives.clone(),
        val_files: vec![],
    };
    let run = |cfg: &liploc_train::TrainConfig, out: &Path, start| {
        train::<liploc_model::CpuTrainBackend>(
            cfg,
            &data,
            out,
            &InitWeights::default(),
            start,
            &Default::default(),
            &mut Silent,
        )
        .unwrap()
    };
    let all = run(&cfg, &whole, liploc_train::Start::New);
    let mut first = cfg.clone();
    first.epochs = 1;
    run(&first, &resumed, liploc_train::Start::New);
    let again = run(&cfg, &resumed, liploc_train::Start::Resume);
    assert_eq!(all.len(), 2);
    for (a, b) in all.iter().zip(&again) {
        assert!((a.train_loss - b.train_loss).abs() < 1e-5, "{a:?} vs {b:?}");
    }

    let ckpt = liploc_checkpoint::load_checkpoint::<liploc_model::CpuBackend>(
        &whole,
        "model.safetensors",
        &Default::default(),
    )
    .unwrap();
    let x = burn::tensor::Tensor::<liploc_model::CpuBackend, 4>::from_data(
        burn::tensor::TensorData::new(
            (0..2 * 3 * 32 * 32)
                .map(|i| (i % 13) as f32 / 13.0)
                .collect::<Vec<f32>>(),
            [2, 3, 32, 32],
        ),
        &Default::default(),
    );
    let reference: Vec<f32> = ckpt
        .model
        .embed_camera(x.clone(), true)
        .into_data()
        .to_vec()
        .unwrap();
    assert_eq!(reference.len(), 2 * cfg.model.projection_dim);
    for e in reference.chunks(cfg.model.projection_dim) {
        let norm: f32 = e.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-4, "norm {norm}");
    }

    let out = dir.path().join("vlad.safetensors");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_liploc-export"))
        .arg(&whole)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("cannot load") && err.contains("NetVLAD"),
        "{err}"
    );
    assert!(err.contains("standardised per image"), "{err}");
    let exported = TensorSource::from_bytes(&std::fs::read(&out).unwrap()).unwrap();
    assert!(exported
        .keys()
        .any(|k| k == "encoder_camera.vlad.centroids"));
    // The exported file carries every weight: a fresh NetVLAD model loaded from it
    // embeds as the run does.
    let fresh = LipLoc::<liploc_model::CpuBackend>::new(&cfg.model, &Default::default());
    let (fresh, _) = load_from(fresh, &exported, "", "");
    let e: Vec<f32> = fresh.embed_camera(x, true).into_data().to_vec().unwrap();
    assert_eq!(e, reference);
}

/// A missing run directory: one line naming the argument, then the file and its cause.
#[test]
fn a_missing_run_names_its_argument_once() {
    let dir = tempfile::tempdir().unwrap();
    let (run, out) = (dir.path().join("run"), dir.path().join("x.pth"));
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_liploc-export"))
        .arg(&run)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    liploc_cli::assert_error(
        &o,
        "liploc-export",
        &format!(
            "RUN_DIR: {}: No such file or directory (os error 2)",
            run.join("config.json").display()
        ),
    );
    assert!(!out.exists());
}
