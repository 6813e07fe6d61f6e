//! The Slurm example (`scripts/cluster/slurm-array.sh`) run without Slurm: `sbatch` and
//! `scontrol` are stubs on PATH and the stage programs are stubs in `BIN` that log their
//! arguments, so the chain of jobs, the arguments of each stage and the preemption path
//! (SIGTERM, exit 75, requeue, resume) are checked as the script runs them.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/cluster/slurm-array.sh")
}

struct Cluster {
    dir: PathBuf,
}

fn executable(path: &Path, body: &str) {
    std::fs::write(path, format!("#!/usr/bin/env bash\n{body}")).unwrap();
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755)).unwrap();
}

impl Cluster {
    /// Stubs: `sbatch` prints job ids 101, 102, ...; `scontrol`; every stage program
    /// logs `name args` (liploc-train as `trainer` says: see [`Self::trainer`]).
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("liploc-slurm-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        for d in ["path", "bin", "work"] {
            std::fs::create_dir_all(dir.join(d)).unwrap();
        }
        let log = dir.join("log");
        executable(
            &dir.join("path/sbatch"),
            &format!(
                "n=$(grep -c '^sbatch' {log:?} 2>/dev/null || true)\necho \"sbatch $*\" >> {log:?}\necho $((101 + n))\n"
            ),
        );
        executable(
            &dir.join("path/scontrol"),
            &format!("echo \"scontrol $*\" >> {log:?}\n"),
        );
        for stage in [
            "liploc-preprocess",
            "liploc-embed",
            "liploc-retrieve",
            "liploc-evaluate",
        ] {
            executable(
                &dir.join("bin").join(stage),
                &format!("echo \"{stage} $*\" >> {log:?}\n"),
            );
        }
        let c = Cluster { dir };
        c.trainer("exit 0");
        c
    }

    /// The stub trainer: logs its arguments, then runs `then` (bash).
    fn trainer(&self, then: &str) {
        let log = self.dir.join("log");
        executable(
            &self.dir.join("bin/liploc-train"),
            &format!("echo \"liploc-train $*\" >> {log:?}\n{then}\n"),
        );
    }

    fn command(&self, stage: &str) -> Command {
        let mut c = Command::new("bash");
        c.arg(script())
            .arg(stage)
            .current_dir(&self.dir)
            .env(
                "PATH",
                format!(
                    "{}:{}",
                    self.dir.join("path").display(),
                    std::env::var("PATH").unwrap()
                ),
            )
            .env("KITTI_ROOT", self.dir.join("kitti"))
            .env("WORK", self.dir.join("work"))
            .env("BIN", self.dir.join("bin"))
            .env_remove("SLURM_ARRAY_TASK_ID")
            .env_remove("SLURM_JOB_ID");
        c
    }

    fn run(&self, stage: &str, env: &[(&str, &str)]) -> Output {
        let mut c = self.command(stage);
        c.envs(env.iter().copied());
        c.output().unwrap()
    }

    /// The log's lines since the last call.
    fn take_log(&self) -> Vec<String> {
        let path = self.dir.join("log");
        let text = std::fs::read_to_string(&path).unwrap_or_default();
        let _ = std::fs::remove_file(&path);
        text.lines().map(str::to_owned).collect()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

#[test]
fn submit_chains_the_stages_and_makes_training_preemptible() {
    let c = Cluster::new("submit");
    let o = c.run("submit", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let calls = c.take_log();
    let script = script().display().to_string();
    let stages = ["preprocess", "merge-frames", "train", "embed", "evaluate"];
    assert_eq!(calls.len(), stages.len(), "{calls:#?}");
    for (i, (call, stage)) in calls.iter().zip(stages).enumerate() {
        assert!(
            call.ends_with(&format!("{script} {stage}")),
            "job {i} runs {stage}: {call}"
        );
        // Each job waits for the one before it, by the id sbatch printed for it.
        if i > 0 {
            assert!(
                call.contains(&format!("--dependency=afterok:{}", 100 + i)),
                "{call}"
            );
        }
    }
    assert!(calls[0].contains("--array=0-7") && calls[3].contains("--array=0-7"));
    let train = &calls[2];
    for flag in ["--signal=B:TERM@120", "--requeue", "--gres=gpu:1"] {
        assert!(train.contains(flag), "{flag} missing: {train}");
    }
    // Every stage the chain submits is one the script runs.
    let o = c.run("no-such-stage", &[]);
    assert_eq!(o.status.code(), Some(2));

    // With mapping drives, a map array after training and its merge after the array.
    let o = c.run("submit", &[("MAP_FRAMES", "a.mcap b.mcap")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let calls = c.take_log();
    assert_eq!(calls.len(), 7, "{calls:#?}");
    assert!(
        calls[5].ends_with(&format!("{script} map"))
            && calls[5].contains("--dependency=afterok:103")
            && calls[5].contains("--array=0-7"),
        "{}",
        calls[5]
    );
    assert!(
        calls[6].ends_with(&format!("{script} merge-map"))
            && calls[6].contains("--dependency=afterok:106"),
        "{}",
        calls[6]
    );
}

#[test]
fn the_array_stages_call_the_stage_programs_with_their_shard() {
    let c = Cluster::new("stages");
    let env = [("SLURM_ARRAY_TASK_ID", "3"), ("SLURM_CPUS_PER_TASK", "4")];
    let o = c.run("preprocess", &env);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let calls = c.take_log();
    // The five training sequences and the query sequence, shard 3 of 8 each.
    assert_eq!(calls.len(), 6, "{calls:#?}");
    let work = c.dir.join("work");
    for (call, seq) in calls.iter().zip(["03", "04", "05", "06", "07", "08"]) {
        for part in [
            "liploc-preprocess --dataset kitti".to_string(),
            format!("--sequence {seq} "),
            "--shard 3/8 --threads 4".into(),
            format!("--out {}/frames/{seq}.shard3.mcap", work.display()),
        ] {
            assert!(call.contains(&part), "{part} missing: {call}");
        }
    }
    let o = c.run("embed", &env);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let calls = c.take_log();
    assert_eq!(calls.len(), 2, "{calls:#?}");
    for (call, m) in calls.iter().zip(["camera", "lidar"]) {
        assert!(
            call.starts_with("liploc-embed --checkpoint")
                && call.contains(&format!("--modality {m}"))
                && call.contains(&format!("08.{m}.shard3.safetensors")),
            "{call}"
        );
    }
    let o = c.run("evaluate", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let calls = c.take_log();
    let programs: Vec<&str> = calls.iter().map(|l| l.split(' ').next().unwrap()).collect();
    assert_eq!(
        programs,
        [
            "liploc-embed",
            "liploc-embed",
            "liploc-retrieve",
            "liploc-evaluate"
        ]
    );
    assert!(calls[0].starts_with("liploc-embed merge"), "{}", calls[0]);

    // The map array: shard I of N of every mapping drive, then the shards merged.
    let map_env = [env[0], env[1], ("MAP_FRAMES", "f/a.mcap f/b.mcap")];
    let o = c.run("map", &map_env);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let calls = c.take_log();
    assert_eq!(calls.len(), 1, "{calls:#?}");
    for part in [
        "liploc-embed map --checkpoint".to_string(),
        "--frames f/a.mcap f/b.mcap --shard 3/8 --threads 4".into(),
        format!("--out {}/maps/town.shard3.map.safetensors", work.display()),
    ] {
        assert!(calls[0].contains(&part), "{part} missing: {}", calls[0]);
    }
    let o = c.run("map", &env);
    assert_ne!(o.status.code(), Some(0), "no mapping drives given");
    assert!(String::from_utf8_lossy(&o.stderr).contains("MAP_FRAMES"));
    assert!(c.take_log().is_empty());
    let o = c.run("merge-map", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        c.take_log(),
        [format!(
            "liploc-embed merge --out {0}/maps/town.map.safetensors {0}/maps/town.shard*.map.safetensors",
            work.display()
        )]
    );
}

/// Waits for `path` to exist (the stub trainer's sign that it runs).
fn wait_for(path: &Path) {
    let t = Instant::now();
    while !path.exists() {
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "{} never came",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_preempted_training_job_requeues_itself_and_resumes() {
    let c = Cluster::new("preempt");
    let started = c.dir.join("started");
    // A trainer that runs until SIGTERM, then stops as liploc-train does (exit 75).
    c.trainer(&format!(
        "trap 'echo stopped >> {:?}; exit 75' TERM\ntouch {started:?}\nwhile :; do sleep 0.05; done",
        c.dir.join("log")
    ));
    let mut job = c
        .command("train")
        .env("SLURM_JOB_ID", "4242")
        .spawn()
        .unwrap();
    wait_for(&started);
    // Slurm's --signal=B:TERM signals the batch shell only; the script passes it on.
    std::thread::sleep(Duration::from_millis(200));
    let killed = Command::new("kill")
        .args(["-TERM", &job.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let status = job.wait().unwrap();
    assert_eq!(status.code(), Some(0), "a preempted job ends cleanly");
    let calls = c.take_log();
    assert_eq!(calls.len(), 3, "{calls:#?}");
    let work = c.dir.join("work");
    assert!(
        calls[0].starts_with("liploc-train --frames")
            && calls[0].contains(&format!("--out {}/run --force", work.display())),
        "a first start trains from scratch: {}",
        calls[0]
    );
    assert_eq!(calls[1], "stopped");
    assert_eq!(calls[2], "scontrol requeue 4242");

    // The requeued job finds the run's state and resumes it.
    std::fs::create_dir_all(work.join("run/state")).unwrap();
    std::fs::write(work.join("run/state/latest"), "3").unwrap();
    c.trainer("exit 0");
    let o = c.run("train", &[("SLURM_JOB_ID", "4242")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        c.take_log(),
        [format!("liploc-train --resume {}/run", work.display())]
    );

    // A trainer that fails is a failed job, not a requeue.
    c.trainer("exit 1");
    let o = c.run("train", &[("SLURM_JOB_ID", "4242")]);
    assert_eq!(o.status.code(), Some(1));
    let calls = c.take_log();
    assert!(
        calls.iter().all(|l| !l.starts_with("scontrol")),
        "{calls:#?}"
    );
}
