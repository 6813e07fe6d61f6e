//! The short fault-injection run of `make test`: two kills of every stage and the whole
//! bad-input catalogue, on the binaries `cargo test --workspace` builds beside this test.

use liploc_faults::{bad_inputs, kills, report, Pipeline};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

/// target/<profile>, where cargo puts the stage binaries it builds for the workspace's
/// integration tests.
fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent().and_then(Path::parent).unwrap().to_path_buf()
}

fn newest_source(dir: &Path) -> SystemTime {
    let mut newest = SystemTime::UNIX_EPOCH;
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        let t = if p.is_dir() {
            newest_source(&p)
        } else if p.extension().is_some_and(|x| x == "rs") {
            e.metadata().unwrap().modified().unwrap()
        } else {
            continue;
        };
        newest = newest.max(t);
    }
    newest
}

#[test]
fn every_stage_survives_kills_and_answers_bad_inputs_cleanly() {
    let bin = bin_dir();
    let crates = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    // Each binary with the crates it is built from: it must be newer than their sources
    // (cargo test --workspace relinks whatever changed; a lone `cargo test -p` may not).
    let model = ["model", "checkpoint", "lidar", "pth", "resize"];
    let table: [(&str, Vec<&str>); 7] = [
        ("liploc-synth", vec!["synth", "fisheye"]),
        (
            "liploc-preprocess",
            vec!["preprocess", "datasets", "lidar", "resize", "fisheye"],
        ),
        ("liploc-train", [&["train"][..], &model].concat()),
        ("liploc-embed", [&["embed"][..], &model].concat()),
        ("liploc-retrieve", vec!["retrieve", "search"]),
        ("liploc-evaluate", vec!["evaluate", "lidar"]),
        ("liploc-export", [&["export"][..], &model].concat()),
    ];
    for (b, own) in &table {
        let sources = own
            .iter()
            .chain(&["core", "cli"])
            .map(|c| newest_source(&crates.join(c).join("src")))
            .max()
            .unwrap();
        let path = bin.join(b);
        let built = std::fs::metadata(&path)
            .unwrap_or_else(|_| panic!("{} is missing: run the whole suite (`make test`, i.e. cargo test --workspace), which builds every stage binary", path.display()))
            .modified()
            .unwrap();
        assert!(
            built >= sources,
            "{} is older than its sources: run `cargo test --workspace` (make test)",
            path.display()
        );
    }
    let work = tempfile::tempdir().unwrap();
    let p = Pipeline::new(&bin, work.path()).unwrap();
    let mut outcomes = Vec::new();
    for s in p.stages() {
        outcomes.push(kills::kill_stage(&p, &s, 2, 7).unwrap());
    }
    let cases = bad_inputs::run_all(&p, &work.path().join("bad")).unwrap();
    assert!(cases.len() >= 30, "{} cases", cases.len());
    let md = report::markdown(
        &outcomes,
        &cases,
        "cargo test -p liploc-faults",
        "the test machine",
    );
    assert!(report::all_clean(&outcomes, &cases), "{md}");
}
