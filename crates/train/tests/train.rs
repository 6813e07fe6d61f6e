//! Training on test-made frames files: the loss falls, every group learns at its own rate,
//! resume repeats an uninterrupted run, and bad inputs are refused.

use liploc_model::weights::named_tensors;
use liploc_model::{CpuTrainBackend as B, LipLoc, ModelConfig};
use liploc_testkit::{frames_file, tiny_config};
use liploc_train::data::{make_batch, BatchSpec, FrameSet};
use liploc_train::{
    optimizers, step, train, InitWeights, Peer, Silent, Start, TrainConfig, TrainData,
};
use std::path::{Path, PathBuf};

/// Burn's CPU backend has one process-wide RNG (seeded by `train`); tests that train
/// take turns so that runs stay reproducible.
static BACKEND_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

type Named = std::collections::BTreeMap<String, liploc_model::weights::NamedTensor>;

fn group_deltas(a: &Named, after: &LipLoc<B>) -> Vec<(String, f32)> {
    let (b, _) = named_tensors::<B, _>(after);
    a.iter()
        .map(|(k, t)| {
            (
                k.clone(),
                t.data
                    .iter()
                    .zip(&b[k].data)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f32::max),
            )
        })
        .collect()
}

/// The first 8 frames of a test-made frames file of 16 (seed `seed`) as a batch for `cfg`'s
/// input sizes, without augmentation.
fn first_batch(cfg: &TrainConfig, seed: u64) -> liploc_train::data::Batch {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("f.mcap");
    frames_file(&path, 16, seed, true);
    let set = FrameSet::open(&[path], 64).unwrap();
    let spec = BatchSpec {
        camera_size: cfg.model.camera_input,
        lidar_size: cfg.model.lidar_input,
        input: cfg.input,
        augment: false,
        negatives: false,
        positive_radius_m: None,
        cross_drive_share: 0.0,
        seed: 0,
        epoch: 0,
    };
    make_batch(&set, &(0..8).collect::<Vec<_>>(), &spec, 0).unwrap()
}

#[test]
fn one_step_moves_each_group_by_its_learning_rate_and_steps_reduce_the_loss() {
    let _turn = BACKEND_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let cfg = tiny_config();
    let batch = first_batch(&cfg, 1);
    let device = Default::default();
    let model = LipLoc::<B>::new(&cfg.model, &device);
    // Reading the parameters also materialises burn's lazily initialised ones.
    let (before, _) = named_tensors::<B, _>(&model);
    let mut opt = optimizers::<B>(&cfg);
    let lrs = [cfg.lr_camera, cfg.lr_lidar, cfg.lr_head]; // 1e-5, 1e-4, 1e-3 (release)
    let (model, first_loss) = step(
        model,
        &mut opt,
        &cfg.model,
        &batch,
        lrs,
        &device,
        &Peer::solo(),
    )
    .unwrap();
    let deltas = group_deltas(&before, &model);
    let max_of = |prefix: &str| {
        deltas
            .iter()
            .filter(|(k, _)| k.starts_with(prefix))
            .map(|d| d.1)
            .fold(0.0, f32::max)
    };
    // Adam's first step moves a parameter by about lr (the update is m / sqrt(v) = sign(g)).
    for (prefix, lr) in [
        ("encoder_camera", 1e-5),
        ("encoder_lidar", 1e-4),
        ("projection_", 1e-3),
    ] {
        let d = max_of(prefix) as f64;
        assert!(d > 0.5 * lr && d < 1.5 * lr, "{prefix}: moved {d}, lr {lr}");
    }
    // Every tensor of every group received a gradient.
    for (k, d) in &deltas {
        assert!(*d > 0.0, "{k} did not move");
    }
    let mut model = model;
    let mut cfg_fast = cfg.clone();
    cfg_fast.lr_camera = 1e-3;
    cfg_fast.lr_lidar = 1e-3;
    let mut last = first_loss;
    for _ in 0..40 {
        let (m, l) = step(
            model,
            &mut opt,
            &cfg_fast.model,
            &batch,
            [1e-3; 3],
            &device,
            &Peer::solo(),
        )
        .unwrap();
        model = m;
        last = l;
    }
    assert!(last < 0.8 * first_loss, "loss {first_loss} -> {last}");
}

fn run(
    cfg: &TrainConfig,
    files: &[PathBuf],
    out: &Path,
    resume: bool,
) -> liploc_core::Result<Vec<liploc_train::EpochMetrics>> {
    let data = TrainData {
        train_files: files.to_vec(),
        val_files: vec![],
    };
    train::<B>(
        cfg,
        &data,
        out,
        &InitWeights::default(),
        if resume { Start::Resume } else { Start::New },
        &Default::default(),
        &mut Silent,
    )
}

#[test]
fn resume_repeats_an_uninterrupted_run_and_the_run_dir_is_complete() {
    let _turn = BACKEND_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("f.mcap");
    frames_file(&path, 24, 2, true);
    let files = vec![path];
    let cfg = tiny_config();
    let whole = run(&cfg, &files, &dir.path().join("a"), false).unwrap();
    let mut first = cfg.clone();
    first.epochs = 1;
    run(&first, &files, &dir.path().join("b"), false).unwrap();
    let resumed = run(&cfg, &files, &dir.path().join("b"), true).unwrap();
    assert_eq!(resumed.len(), 2);
    for (a, b) in whole.iter().zip(&resumed) {
        assert!(
            (a.train_loss - b.train_loss).abs() < 1e-5,
            "epoch {}: {} vs {}",
            a.epoch,
            a.train_loss,
            b.train_loss
        );
        assert!((a.val_loss - b.val_loss).abs() < 1e-5);
    }
    for f in [
        "config.json",
        "model.safetensors",
        "last.safetensors",
        "metrics.jsonl",
        "loss.svg",
        "lr.svg",
        "state/latest",
    ] {
        assert!(dir.path().join("a").join(f).is_file(), "{f} missing");
    }
    let lines = std::fs::read_to_string(dir.path().join("a/metrics.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 2);
    // Resuming with another configuration is refused, naming what differs.
    let mut other = cfg.clone();
    other.lr_head = 5e-4;
    let err = run(&other, &files, &dir.path().join("b"), true)
        .unwrap_err()
        .to_string();
    assert!(err.contains("lr_head"), "{err}");

    // The binary: --resume refuses flags that would change the run, naming them.
    let b = dir.path().join("b");
    for (args, needle) in [
        (vec!["--lr-head", "5e-4"], "lr_head"),
        (vec!["--frames", "x.mcap"], "--frames"),
        (vec!["--model", "vit_micro"], "--model"),
    ] {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_liploc-train"))
            .arg("--resume")
            .arg(&b)
            .args(&args)
            .arg("-q")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }

    // A new run into an existing run directory is refused; --force starts it over.
    let err = run(&cfg, &files, &dir.path().join("a"), false)
        .unwrap_err()
        .to_string();
    assert!(err.contains("--resume") && err.contains("--force"), "{err}");
    let data = TrainData {
        train_files: files.clone(),
        val_files: vec![],
    };
    let mut short = cfg.clone();
    short.epochs = 1;
    let again = train::<B>(
        &short,
        &data,
        &dir.path().join("a"),
        &InitWeights::default(),
        Start::Replace,
        &Default::default(),
        &mut Silent,
    )
    .unwrap();
    assert_eq!(again.len(), 1);
    let lines = std::fs::read_to_string(dir.path().join("a/metrics.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 1, "the old run's metrics are gone");

    // A frames file that changed since the run started is named on resume.
    let mut bytes = std::fs::read(&files[0]).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 1;
    std::fs::write(&files[0], &bytes).unwrap();
    let err = run(&cfg, &files, &dir.path().join("a"), true)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("f.mcap") && err.contains("changed since"),
        "{err}"
    );

    // Something that is not a run is never replaced.
    let notes = dir.path().join("notes");
    std::fs::create_dir_all(&notes).unwrap();
    std::fs::write(notes.join("todo.txt"), "keep").unwrap();
    let err = train::<B>(
        &cfg,
        &data,
        &notes,
        &InitWeights::default(),
        Start::Replace,
        &Default::default(),
        &mut Silent,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("not a liploc run"), "{err}");
    assert!(notes.join("todo.txt").is_file());
}

#[test]
fn bad_inputs_are_refused() {
    let _turn = BACKEND_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let (a, b, tiny) = (
        dir.path().join("a.mcap"),
        dir.path().join("b.mcap"),
        dir.path().join("t.mcap"),
    );
    frames_file(&a, 12, 3, true);
    frames_file(&b, 12, 4, false);
    frames_file(&tiny, 1, 5, true);
    let cfg = tiny_config();
    let err = run(&cfg, &[a.clone(), b], &dir.path().join("r1"), false)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("preprocessed differently") && err.contains("crop"),
        "{err}"
    );
    let err = run(&cfg, &[a.clone(), tiny], &dir.path().join("r2"), false)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("t.mcap") && err.contains("at least 2"),
        "{err}"
    );
    let mut big = cfg.clone();
    big.batch_size = 64;
    let err = run(
        &big,
        std::slice::from_ref(&a),
        &dir.path().join("r3"),
        false,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("batch size 64"), "{err}");
    // An init checkpoint for another architecture lists what does not fit.
    let other = LipLoc::<liploc_model::CpuBackend>::new(
        &ModelConfig::new("vit_micro").unwrap(),
        &Default::default(),
    );
    let ck = dir.path().join("other.safetensors");
    std::fs::write(
        &ck,
        liploc_checkpoint::model_bytes(&other, &ModelConfig::new("vit_micro").unwrap()),
    )
    .unwrap();
    let data = TrainData {
        train_files: vec![a],
        val_files: vec![],
    };
    let init = InitWeights {
        full: Some(ck),
        ..Default::default()
    };
    let err = train::<B>(
        &cfg,
        &data,
        &dir.path().join("r4"),
        &init,
        Start::New,
        &Default::default(),
        &mut Silent,
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("does not fit") && err.contains("other shapes"),
        "{err}"
    );
}

#[test]
fn an_unavailable_device_is_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("f.mcap");
    frames_file(&frames, 8, 2, true);
    let cases: &[(&str, &str, i32)] = if cfg!(feature = "cuda") {
        &[("tpu", "unknown device", 2)]
    } else {
        // A device this build cannot use is a runtime error; an unknown name, a usage error.
        &[
            ("cuda:0", "built without CUDA", 1),
            ("tpu", "unknown device", 2),
        ]
    };
    for &(device, message, code) in cases {
        let out = dir.path().join(format!("run-{device}"));
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_liploc-train"))
            .args([
                "--model",
                "vit_nano",
                "--camera-input-size",
                "32x16",
                "--lidar-input-size",
                "40x8",
            ])
            .args(["--batch", "4", "--epochs", "1", "-q", "--device", device])
            .arg("--frames")
            .arg(&frames)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(code), "{err}");
        assert!(err.contains(message), "{err}");
        assert!(!out.exists(), "{device}: {} was created", out.display());
    }
}

fn cell_means(lidar: &[f32], n: usize, [h, w]: [usize; 2], cell: usize) -> Vec<f32> {
    let mut out = Vec::new();
    for i in 0..n {
        let plane = &lidar[i * 3 * h * w..][..h * w];
        for r in 0..h / cell {
            for c in 0..w / cell {
                let mut sum = 0.0;
                for y in r * cell..(r + 1) * cell {
                    for x in c * cell..(c + 1) * cell {
                        sum += plane[y * w + x];
                    }
                }
                out.push(sum / (cell * cell) as f32);
            }
        }
    }
    out
}

#[test]
fn range_prediction_adds_its_weighted_error_and_training_lowers_it() {
    use burn::module::AutodiffModule;
    use liploc_model::{CpuBackend, RangePrediction};
    use liploc_train::step::batch_loss;
    let _turn = BACKEND_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let mut cfg = tiny_config();
    cfg.model.range_prediction = Some(RangePrediction {
        weight: 0.5,
        cell: 4,
    });
    cfg.model.validate().unwrap();
    let batch = first_batch(&cfg, 3);
    let target = cell_means(&batch.lidar, batch.n, cfg.model.lidar_input, 4);
    assert_eq!(target.len(), 8 * 2 * 10);
    // The range error of a model's prediction on this batch, by hand from its output.
    let error = |model: &LipLoc<CpuBackend>| -> f32 {
        let x = burn::tensor::Tensor::<CpuBackend, 4>::from_data(
            burn::tensor::TensorData::new(batch.camera.clone(), [8, 3, 16, 32]),
            &Default::default(),
        );
        let (_, predicted) = model.embed_camera_predicting_range(x, true);
        let p = predicted.unwrap().into_data().to_vec::<f32>().unwrap();
        assert_eq!(p.len(), target.len());
        p.iter()
            .zip(&target)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f32>()
            / p.len() as f32
    };
    // On the inference backend (no dropout) the loss is the contrastive loss plus 0.5 x
    // the error; the contrastive loss alone is the same model's under a config without
    // the objective.
    let device = Default::default();
    let model = LipLoc::<CpuBackend>::new(&cfg.model, &device);
    let scalar = |t: burn::tensor::Tensor<CpuBackend, 1>| t.into_data().to_vec::<f32>().unwrap()[0];
    let with = scalar(batch_loss(&model, &cfg.model, &batch, &device).0);
    let mut plain = cfg.model.clone();
    plain.range_prediction = None;
    let without = scalar(batch_loss(&model, &plain, &batch, &device).0);
    let e0 = error(&model);
    assert!(
        e0 > 0.01,
        "an untrained head already predicts the range ({e0})"
    );
    assert!(
        (with - (without + 0.5 * e0)).abs() < 1e-4 * with.abs().max(1.0),
        "{with} != {without} + 0.5 x {e0}"
    );
    // Training steps lower the error (the head and the camera encoder learn it).
    let mut model = LipLoc::<B>::new(&cfg.model, &device);
    let e_start = error(&model.valid());
    let mut opt = optimizers::<B>(&cfg);
    for _ in 0..30 {
        model = step(
            model,
            &mut opt,
            &cfg.model,
            &batch,
            [1e-3; 3],
            &device,
            &Peer::solo(),
        )
        .unwrap()
        .0;
    }
    let e_end = error(&model.valid());
    assert!(e_end < 0.5 * e_start, "range error {e_start} -> {e_end}");
    // Cells that do not tile the input are refused.
    let mut bad = cfg.model.clone();
    bad.range_prediction = Some(RangePrediction {
        weight: 1.0,
        cell: 3,
    });
    assert!(bad.validate().unwrap_err().contains("tile"));
}

#[test]
fn weight_average_is_the_mean_of_its_epochs_and_resumes() {
    use liploc_model::weights::TensorSource;
    let _turn = BACKEND_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("f.mcap");
    frames_file(&path, 24, 2, true);
    let files = vec![path];
    let weights = |run: &str, file: &str| {
        let bytes = std::fs::read(dir.path().join(run).join(file)).unwrap();
        TensorSource::from_safetensors(&bytes).unwrap().into_named()
    };
    let mut cfg = tiny_config();
    cfg.epochs = 3;
    cfg.average_from = Some(2);
    run(&cfg, &files, &dir.path().join("whole"), false).unwrap();
    // Two epochs, then resumed to three: the average of one epoch is that epoch's weights,
    // then the mean of epochs 2 and 3.
    let mut first = cfg.clone();
    first.epochs = 2;
    run(&first, &files, &dir.path().join("b"), false).unwrap();
    let w2 = weights("b", "last.safetensors");
    let avg1 = weights("b", "model.safetensors");
    assert!(avg1.iter().all(|(k, t)| t.data == w2[k].data));
    run(&cfg, &files, &dir.path().join("b"), true).unwrap();
    let w3 = weights("b", "last.safetensors");
    let avg = weights("b", "model.safetensors");
    let mut moved = 0.0f32;
    for (k, t) in &avg {
        for ((a, x2), x3) in t.data.iter().zip(&w2[k].data).zip(&w3[k].data) {
            let mean = (x2 + x3) / 2.0;
            assert!(
                (a - mean).abs() <= 1e-6 * mean.abs().max(1.0),
                "{k}: {a} != ({x2} + {x3}) / 2"
            );
            moved = moved.max((x3 - x2).abs());
        }
    }
    assert!(
        moved > 1e-4,
        "epoch 3 did not change the weights, so the mean shows nothing"
    );
    // The resumed run's average is the uninterrupted run's.
    let whole = weights("whole", "model.safetensors");
    for (k, t) in &whole {
        let d = t
            .data
            .iter()
            .zip(&avg[k].data)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(d < 1e-5, "{k} differs by {d} after a resume");
    }
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("b/config.json")).unwrap()).unwrap();
    assert_eq!(config["best_epoch"], 2);
    assert_eq!(config["train"]["average_from"], 2);
    // An average from past the run's end is refused.
    let mut bad = cfg.clone();
    bad.average_from = Some(4);
    let err = run(&bad, &files, &dir.path().join("c"), false)
        .unwrap_err()
        .to_string();
    assert!(err.contains("average_from"), "{err}");
}

/// A missing input: one line naming the flag, then the file with its cause, once; nothing
/// is written.
#[test]
fn a_missing_input_names_its_flag_and_file_once() {
    let dir = tempfile::tempdir().unwrap();
    let (missing, run) = (dir.path().join("missing.mcap"), dir.path().join("run"));
    let train = |args: &[&std::ffi::OsStr]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_liploc-train"))
            .args(args)
            .arg("-q")
            .output()
            .unwrap()
    };
    let o = train(&[
        "--frames".as_ref(),
        missing.as_os_str(),
        "--out".as_ref(),
        run.as_os_str(),
    ]);
    liploc_cli::assert_error(
        &o,
        "liploc-train",
        &format!(
            "--frames: {}: No such file or directory (os error 2)",
            missing.display()
        ),
    );
    let o = train(&["--resume".as_ref(), run.as_os_str()]);
    liploc_cli::assert_error(
        &o,
        "liploc-train",
        &format!(
            "--resume: {}: No such file or directory (os error 2)",
            run.join("config.json").display()
        ),
    );
    assert!(!run.exists());
}

#[test]
fn an_adapted_run_starts_from_its_base_runs_weights_and_names_it() {
    let _turn = BACKEND_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let (map, other) = (dir.path().join("map.mcap"), dir.path().join("other.mcap"));
    frames_file(&map, 12, 3, true);
    frames_file(&other, 12, 4, false);
    let cfg = tiny_config();
    let base = dir.path().join("base");
    run(&cfg, std::slice::from_ref(&map), &base, false).unwrap();
    let base_config = liploc_checkpoint::CheckpointConfig::read(&base).unwrap();

    // Every weight of the base run's model.safetensors, as the checkpoint loader reads it.
    let from_base = InitWeights {
        run: Some(base.clone()),
        ..Default::default()
    };
    let device = Default::default();
    let loaded =
        liploc_train::state::load_init(LipLoc::<B>::new(&cfg.model, &device), &from_base).unwrap();
    let expected = liploc_checkpoint::load_checkpoint::<B>(&base, "model.safetensors", &device)
        .unwrap()
        .model;
    let (a, _) = named_tensors::<B, _>(&loaded);
    let (b, _) = named_tensors::<B, _>(&expected);
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    assert!(
        a.iter().all(|(k, t)| t.data == b[k].data),
        "a weight differs"
    );

    // At learning rate 0 the adapted run keeps the base run's learnt temperature (a fresh
    // model would start at 1 / 0.07).
    let mut still = cfg.clone();
    (still.lr_camera, still.lr_lidar, still.lr_head, still.epochs) = (0.0, 0.0, 0.0, 1);
    let data = TrainData {
        train_files: vec![map.clone()],
        val_files: vec![],
    };
    let adapted = dir.path().join("adapted");
    let history = train::<B>(
        &still,
        &data,
        &adapted,
        &from_base,
        Start::New,
        &device,
        &mut Silent,
    )
    .unwrap();
    let base_scale = base_config.best_epoch;
    let base_history: Vec<liploc_train::EpochMetrics> =
        std::fs::read_to_string(base.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
    assert_eq!(history[0].logit_scale, base_history[base_scale].logit_scale);
    assert!((history[0].logit_scale - 1.0 / 0.07).abs() > 1e-3);
    let recorded = liploc_checkpoint::CheckpointConfig::read(&adapted)
        .unwrap()
        .base_run
        .expect("an adapted run names its base run");
    assert_eq!(recorded.run, base);
    assert_eq!(recorded.epochs, base_config.epoch);
    assert_eq!(
        recorded.model_blake3,
        liploc_core::provenance::hash_file(&base.join("model.safetensors")).unwrap()
    );
    // A resumed adapted run still names it.
    still.epochs = 2;
    train::<B>(
        &still,
        &data,
        &adapted,
        &InitWeights::default(),
        Start::Resume,
        &device,
        &mut Silent,
    )
    .unwrap();
    let again = liploc_checkpoint::CheckpointConfig::read(&adapted).unwrap();
    assert_eq!(again.base_run, Some(recorded));

    // Frames preprocessed otherwise than the base run's are refused, naming what differs.
    let data = TrainData {
        train_files: vec![other],
        val_files: vec![],
    };
    let err = train::<B>(
        &still,
        &data,
        &dir.path().join("r"),
        &from_base,
        Start::New,
        &device,
        &mut Silent,
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("preprocessed otherwise") && err.contains("crop"),
        "{err}"
    );
    assert!(!dir.path().join("r/config.json").exists());
}
