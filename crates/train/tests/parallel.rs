//! Data-parallel training on burn's collective operations: two CPU replicas (threads of
//! one process, and two processes meeting through the collective's network path) train
//! like one device at their combined batch, step by step; a data-parallel run resumes as
//! it would have gone on.
//!
//! The tiny ViT runs with dropout off: dropout draws from the backend's generator, per
//! replica, not per sample. Augmentation stays on (it is drawn per batch slot, whichever
//! replica builds the slot).

use liploc_checkpoint::LAST_WEIGHTS;
use liploc_model::weights::TensorSource;
use liploc_model::CpuTrainBackend as B;
use liploc_testkit::{frames_file, tiny_config};
use liploc_train::parallel::ALLOW_NODES;
use liploc_train::{train_parallel, InitWeights, Layout, Observer, Start, TrainConfig, TrainData};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Burn's CPU backend has one process-wide generator (seeded by `train`): runs here take
/// turns, so that each draws its initial weights alone.
static BACKEND_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The losses of every step, as rank 0 reports them.
#[derive(Default)]
struct StepLosses(Vec<f64>);

impl Observer for StepLosses {
    fn step(&mut self, loss: f64, _pairs_per_s: f64) {
        self.0.push(loss);
    }
}

fn config() -> TrainConfig {
    let mut cfg = tiny_config();
    cfg.model.dropout = 0.0;
    (cfg.batch_size, cfg.epochs, cfg.max_steps_per_epoch) = (8, 2, Some(2));
    cfg.lr_camera = 1e-3;
    cfg.lr_lidar = 1e-3;
    cfg
}

fn frames(dir: &Path) -> Vec<PathBuf> {
    let path = dir.join("f.mcap");
    frames_file(&path, 24, 5, true);
    vec![path]
}

fn data(files: &[PathBuf]) -> TrainData {
    TrainData {
        train_files: files.to_vec(),
        val_files: vec![],
    }
}

/// Initial weights for every run here (a data-parallel run draws its random ones in
/// another order than one device's first step does).
fn init_weights(cfg: &TrainConfig, dir: &Path) -> InitWeights {
    use burn::tensor::backend::Backend;
    let _turn = BACKEND_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let path = dir.join("init.safetensors");
    if !path.exists() {
        let device = Default::default();
        B::seed(&device, 11);
        let model = liploc_model::LipLoc::<B>::new(&cfg.model, &device);
        std::fs::write(&path, liploc_checkpoint::model_bytes(&model, &cfg.model)).unwrap();
    }
    InitWeights {
        full: Some(path),
        ..Default::default()
    }
}

/// Trains `cfg` into `out` with `replicas` CPU replicas in this process.
fn run(
    cfg: &TrainConfig,
    files: &[PathBuf],
    out: &Path,
    replicas: usize,
    start: Start,
) -> Vec<f64> {
    let init = init_weights(cfg, out.parent().unwrap());
    let _turn = BACKEND_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let mut losses = StepLosses::default();
    train_on(cfg, files, out, &init, start, replicas, &mut losses).unwrap();
    losses.0
}

/// [`train_parallel`] with `replicas` CPU replicas in this process.
fn train_on(
    cfg: &TrainConfig,
    files: &[PathBuf],
    out: &Path,
    init: &InitWeights,
    start: Start,
    replicas: usize,
    obs: &mut dyn Observer,
) -> liploc_core::Result<Vec<liploc_train::EpochMetrics>> {
    let devices = vec![Default::default(); replicas];
    let layout = Layout {
        local: replicas,
        nodes: None,
    };
    train_parallel::<B>(cfg, &data(files), out, init, start, &devices, &layout, obs)
}

fn weights(file: &Path) -> BTreeMap<String, Vec<f32>> {
    let bytes = std::fs::read(file).unwrap();
    let named = TensorSource::from_safetensors(&bytes).unwrap().into_named();
    named.into_iter().map(|(k, t)| (k, t.data)).collect()
}

fn last_weights(run_dir: &Path) -> BTreeMap<String, Vec<f32>> {
    weights(&run_dir.join(LAST_WEIGHTS))
}

/// How far apart two runs' final weights are, relative to how far training moved them
/// from `init`: ||a - b|| / ||a - init|| over all weights. Adam moves a weight whose
/// gradient is rounding noise (the key biases of attention, which softmax ignores) by
/// about its learning rate either way, so single weights may differ by that much; the
/// whole model's difference is what tells equal training from other training.
fn weight_difference(a: &Path, b: &Path, init: &Path) -> f64 {
    let (a, b, init) = (last_weights(a), last_weights(b), weights(init));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    let (mut apart, mut moved) = (0.0f64, 0.0f64);
    for (k, x) in &a {
        let (y, x0) = (&b[k], &init[k]);
        assert_eq!(x.len(), y.len(), "{k}");
        for ((p, q), p0) in x.iter().zip(y).zip(x0) {
            apart += ((p - q) as f64).powi(2);
            moved += ((p - p0) as f64).powi(2);
        }
    }
    (apart / moved).sqrt()
}

fn assert_close(a: &[f64], b: &[f64], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: {a:?} vs {b:?}");
    for (x, y) in a.iter().zip(b) {
        assert!(
            (x - y).abs() <= 1e-4 * x.abs().max(1.0),
            "{what}: {a:?} vs {b:?}"
        );
    }
}

#[test]
fn two_replicas_in_one_process_train_as_one_device_with_their_combined_batch() {
    let dir = tempfile::tempdir().unwrap();
    let files = frames(dir.path());
    let cfg = config();
    let one = run(&cfg, &files, &dir.path().join("one"), 1, Start::New);
    let two = run(&cfg, &files, &dir.path().join("two"), 2, Start::New);
    assert_eq!(one.len(), 4, "2 epochs of 2 steps");
    // The losses move (the comparison is not of a constant), and agree step by step.
    assert!(one.iter().any(|l| (l - one[0]).abs() > 1e-3), "{one:?}");
    assert_close(&one, &two, "per-step losses, 1 device x 8 vs 2 x 4");
    let init = dir.path().join("init.safetensors");
    let d = weight_difference(&dir.path().join("one"), &dir.path().join("two"), &init);
    assert!(
        d < 0.01,
        "final weights differ by {d} of training's movement"
    );
    // Against a run that differs in one thing (its seed), the difference is large: the
    // tolerance above tells equal training from other training.
    let mut other = cfg.clone();
    other.seed += 1;
    run(&other, &files, &dir.path().join("other"), 2, Start::New);
    let d = weight_difference(&dir.path().join("one"), &dir.path().join("other"), &init);
    assert!(d > 0.2, "another seed's weights differ by only {d}");
    // The run records its replicas and which negatives its loss saw.
    let config = liploc_checkpoint::CheckpointConfig::read(&dir.path().join("two")).unwrap();
    let dp = config.data_parallel.expect("a data-parallel run says so");
    assert_eq!(
        (dp.replicas, dp.nodes, dp.negatives.as_str()),
        (2, 1, "gathered")
    );
    assert!(
        liploc_checkpoint::CheckpointConfig::read(&dir.path().join("one"))
            .unwrap()
            .data_parallel
            .is_none()
    );
}

#[test]
fn a_data_parallel_run_resumes_as_it_would_have_gone_on() {
    let dir = tempfile::tempdir().unwrap();
    let files = frames(dir.path());
    let cfg = config();
    let whole = run(&cfg, &files, &dir.path().join("whole"), 2, Start::New);
    let mut first = cfg.clone();
    first.epochs = 1;
    let out = dir.path().join("halves");
    let a = run(&first, &files, &out, 2, Start::New);
    let b = run(&cfg, &files, &out, 2, Start::Resume);
    assert_eq!([a, b].concat(), whole, "per-step losses of 1 + 1 epochs");
    assert_eq!(last_weights(&out), last_weights(&dir.path().join("whole")));
}

#[test]
fn a_batch_that_does_not_divide_among_the_replicas_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let files = frames(dir.path());
    let mut cfg = config();
    cfg.batch_size = 9;
    let out = dir.path().join("run");
    let init = InitWeights::default();
    let err = train_on(
        &cfg,
        &files,
        &out,
        &init,
        Start::New,
        2,
        &mut liploc_train::Silent,
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("batch size 9") && err.contains("2 replicas"),
        "{err}"
    );
    assert!(!out.exists(), "nothing is written");
}

/// A free TCP port on this machine (the kernel's pick, released for the run to take).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// liploc-train runs of [`config`] with one step an epoch (a run's per-epoch metrics are
/// then its per-step losses), from the same initial weights.
struct Cli {
    files: Vec<PathBuf>,
    cfg_path: PathBuf,
    init: PathBuf,
}

impl Cli {
    fn new(dir: &Path) -> Self {
        let mut cfg = config();
        (cfg.epochs, cfg.max_steps_per_epoch) = (3, Some(1));
        let cfg_path = dir.join("train.json");
        std::fs::write(&cfg_path, serde_json::to_string(&cfg).unwrap()).unwrap();
        let init = init_weights(&cfg, dir).full.unwrap();
        Cli {
            files: frames(dir),
            cfg_path,
            init,
        }
    }

    fn train(&self, out: &Path, extra: &[String]) -> Command {
        let mut c = Command::new(env!("CARGO_BIN_EXE_liploc-train"));
        c.arg("--frames").args(&self.files);
        c.arg("--config").arg(&self.cfg_path);
        c.arg("--init-release").arg(&self.init);
        c.arg("--out").arg(out).args(extra);
        c
    }
}

/// A run's per-epoch training losses, from its metrics.jsonl.
fn losses(run: &Path) -> Vec<f64> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let loss =
        |l: &str| serde_json::from_str::<serde_json::Value>(l).unwrap()["train_loss"].as_f64();
    text.lines().map(|l| loss(l).unwrap()).collect()
}

#[test]
fn the_binary_trains_two_cpu_workers_as_one_device() {
    let dir = tempfile::tempdir().unwrap();
    let cli = Cli::new(dir.path());
    let (one, two) = (dir.path().join("one"), dir.path().join("two"));
    let o = cli.train(&one, &[]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = cli
        .train(&two, &["--devices".into(), "cpu,cpu".into()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("2 replicas of batch 4") && err.contains("negatives gathered"),
        "{err}"
    );
    let (a, b) = (losses(&one), losses(&two));
    assert_eq!(a.len(), 3);
    assert_close(
        &a,
        &b,
        "per-step losses, --device cpu x 8 vs --devices cpu,cpu x 4",
    );
    let d = weight_difference(&one, &two, &cli.init);
    assert!(
        d < 0.01,
        "final weights differ by {d} of training's movement"
    );
    let config = liploc_checkpoint::CheckpointConfig::read(&two).unwrap();
    let dp = config.data_parallel.expect("a data-parallel run says so");
    assert_eq!((dp.replicas, dp.nodes), (2, 1));
}

#[test]
#[ignore = "burn-collective 0.21.0's node sync never resets (SyncService::sync clears a copy of \
            its list of synced nodes), so the second all-reduce between processes never returns; \
            run with --ignored once burn is upgraded"]
fn two_processes_meet_through_the_network_and_train_as_one_device() {
    let dir = tempfile::tempdir().unwrap();
    let cli = Cli::new(dir.path());
    let one = dir.path().join("one");
    let o = cli.train(&one, &[]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let port = free_port();
    let two = dir.path().join("two");
    let node = |rank: usize| {
        let flags = [
            "--nodes".to_string(),
            "2".into(),
            "--node-rank".into(),
            rank.to_string(),
            "--coordinator".into(),
            format!("127.0.0.1:{port}"),
            "--node-address".into(),
            "127.0.0.1".into(),
        ];
        let log = std::fs::File::create(dir.path().join(format!("node{rank}.log"))).unwrap();
        cli.train(&two, &flags)
            .env(ALLOW_NODES, "1")
            .stdout(std::process::Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap()
    };
    let mut nodes = [node(0), node(1)];
    // A collective that never completes is a failure, not a hung test.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    for rank in 0..2 {
        let status = loop {
            if let Some(status) = nodes[rank].try_wait().unwrap() {
                break Some(status);
            }
            if std::time::Instant::now() > deadline {
                break None;
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        };
        let log =
            |r: usize| std::fs::read_to_string(dir.path().join(format!("node{r}.log"))).unwrap();
        if !status.is_some_and(|s| s.success()) {
            nodes.iter_mut().for_each(|n| drop(n.kill()));
            panic!(
                "node {rank}: {status:?}\nnode 0: {}\nnode 1: {}",
                log(0),
                log(1)
            );
        }
    }
    let (a, b) = (losses(&one), losses(&two));
    assert_eq!(a.len(), 3);
    assert!(a.iter().any(|l| (l - a[0]).abs() > 1e-3), "{a:?}");
    assert_close(&a, &b, "per-step losses, 1 process x 8 vs 2 processes x 4");
    let d = weight_difference(&one, &two, &cli.init);
    assert!(
        d < 0.01,
        "final weights differ by {d} of training's movement"
    );
    let config = liploc_checkpoint::CheckpointConfig::read(&two).unwrap();
    let dp = config.data_parallel.expect("a data-parallel run says so");
    assert_eq!((dp.replicas, dp.nodes), (2, 2));
}

#[test]
fn a_run_across_nodes_is_held_back_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let files = frames(dir.path());
    let out = dir.path().join("run");
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-train"))
        .arg("--frames")
        .args(&files)
        .args(["--out".as_ref(), out.as_os_str()])
        .args([
            "--nodes",
            "2",
            "--node-rank",
            "0",
            "--coordinator",
            "127.0.0.1:1",
        ])
        .env_remove(ALLOW_NODES)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("burn-collective 0.21.0") && err.contains("--devices"),
        "{err}"
    );
    assert!(!out.exists(), "nothing is written");
}

/// Asks to stop after `after` steps (rank 0's observer: the signal handler's part).
struct StopAfter {
    after: usize,
    seen: usize,
}

impl Observer for StopAfter {
    fn step(&mut self, _loss: f64, _pairs_per_s: f64) {
        self.seen += 1;
    }
    fn should_stop(&mut self) -> bool {
        self.seen >= self.after
    }
}

#[test]
fn replicas_stop_together_and_the_run_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let files = frames(dir.path());
    let cfg = config();
    let whole = run(&cfg, &files, &dir.path().join("whole"), 2, Start::New);
    let init = init_weights(&cfg, dir.path());
    let out = dir.path().join("stopped");
    {
        let _turn = BACKEND_RNG.lock().unwrap_or_else(|e| e.into_inner());
        // A stop asked for during epoch 1's first step: every replica stops after it, the
        // epoch is abandoned and epoch 0's state is what is on disk.
        let mut stop = StopAfter { after: 3, seen: 0 };
        let err = train_on(&cfg, &files, &out, &init, Start::New, 2, &mut stop).unwrap_err();
        assert!(matches!(err, liploc_core::Error::Stopped(_)), "{err}");
        assert_eq!(
            stop.seen, 3,
            "no replica went past the step it was stopped after"
        );
    }
    let config = liploc_checkpoint::CheckpointConfig::read(&out).unwrap();
    assert_eq!(config.epoch, 1, "epoch 0 complete, epoch 1 abandoned");
    let rest = run(&cfg, &files, &out, 2, Start::Resume);
    assert_eq!(
        rest,
        whole[2..],
        "the resumed epoch repeats the uninterrupted one"
    );
    assert_eq!(last_weights(&out), last_weights(&dir.path().join("whole")));
}
