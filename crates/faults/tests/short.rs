//! The short fault-injection run of `make test`: two kills of every stage and the whole
//! bad-input catalogue, on the binaries `cargo test --workspace` builds beside this test.

use liploc_faults::{bad_inputs, kills, report, Pipeline};
use liploc_repo_checks::{crate_graph, reachable};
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
    // Each stage binary must be newer than the sources of its crate and of every liploc
    // crate it depends on (read from the Cargo.toml files): cargo test --workspace relinks
    // whatever changed; a lone `cargo test -p` may not.
    let graph = crate_graph(&Path::new(env!("CARGO_MANIFEST_DIR")).join(".."));
    let work = tempfile::tempdir().unwrap();
    let p = Pipeline::new(&bin, work.path()).unwrap();
    let mut binaries: Vec<String> = p
        .stages()
        .iter()
        .map(|s| {
            s.program
                .file_name()
                .unwrap()
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    binaries.sort();
    binaries.dedup();
    for name in &binaries {
        let name = name.as_str();
        assert!(graph.contains_key(name), "{name} is no workspace crate");
        let sources = reachable(&graph, name)
            .iter()
            .chain(std::iter::once(&name.to_string()))
            .map(|c| newest_source(&graph[c].dir.join("src")))
            .max()
            .unwrap();
        let path = bin.join(name);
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
    let mut outcomes = Vec::new();
    for signal in [kills::Signal::Kill, kills::Signal::Term] {
        for s in p.stages() {
            outcomes.push(kills::kill_stage(&p, &s, 2, 7, signal).unwrap());
        }
    }
    // SIGTERM landed on the trainer while it trained at least once: it stopped between
    // steps (exit 75, checked per kill) rather than being killed.
    let term_train = outcomes
        .iter()
        .find(|o| o.signal == kills::Signal::Term && o.stage == "train")
        .unwrap();
    assert!(term_train.landed > 0, "{term_train:?}");
    let cases = bad_inputs::run_all(&p, &work.path().join("bad")).unwrap();
    assert!(cases.len() >= 30, "{} cases", cases.len());
    for stage in ["train", "evaluate", "localize"] {
        let refused =
            |c: &&bad_inputs::CaseOutcome| c.stage == stage && c.name.starts_with("second");
        assert!(
            cases.iter().any(|c| refused(&c)),
            "no second-writer case of {stage}"
        );
    }
    let md = report::markdown(
        &outcomes,
        &cases,
        "cargo test -p liploc-faults",
        "the test machine",
    );
    assert!(report::all_clean(&outcomes, &cases), "{md}");
}
