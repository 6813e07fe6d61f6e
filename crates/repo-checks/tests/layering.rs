//! The crate graph keeps its layers: no stage crate depends on another stage crate (in
//! normal dependencies), so reading a checkpoint never pulls in the trainer. Read from
//! the workspace's Cargo.toml files.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

const STAGES: [&str; 8] = [
    "liploc-preprocess",
    "liploc-train",
    "liploc-export",
    "liploc-embed",
    "liploc-retrieve",
    "liploc-evaluate",
    "liploc-synth",
    "liploc-localize",
];

/// Package name -> the liploc crates in its `[dependencies]` (not dev or build).
fn graph() -> BTreeMap<String, BTreeSet<String>> {
    let crates = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut g = BTreeMap::new();
    for entry in std::fs::read_dir(&crates).unwrap() {
        let manifest = entry.unwrap().path().join("Cargo.toml");
        let Ok(text) = std::fs::read_to_string(&manifest) else {
            continue;
        };
        let (mut name, mut section, mut deps) = (None, String::new(), BTreeSet::new());
        for line in text.lines().map(str::trim) {
            if line.starts_with('[') {
                section = line.to_string();
                continue;
            }
            let key = line.split(['=', '.', ' ']).next().unwrap_or("");
            if section == "[package]" && key == "name" {
                name = line.split('"').nth(1).map(str::to_string);
            }
            if section == "[dependencies]" && key.starts_with("liploc-") {
                deps.insert(key.to_string());
            }
        }
        g.insert(name.expect("a package name"), deps);
    }
    g
}

fn reachable(g: &BTreeMap<String, BTreeSet<String>>, from: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut todo = vec![from.to_string()];
    while let Some(c) = todo.pop() {
        for d in g.get(&c).into_iter().flatten() {
            if seen.insert(d.clone()) {
                todo.push(d.clone());
            }
        }
    }
    seen
}

#[test]
fn no_stage_depends_on_another_stage() {
    let g = graph();
    assert!(g.len() >= 15, "found only {:?}", g.keys());
    for stage in STAGES {
        assert!(g.contains_key(stage), "{stage} not found");
        let deps = reachable(&g, stage);
        let stages: Vec<_> = deps
            .iter()
            .filter(|d| STAGES.contains(&d.as_str()))
            .collect();
        assert!(stages.is_empty(), "{stage} depends on {stages:?}");
        assert!(
            !deps.contains("liploc-testkit"),
            "{stage} depends on the testkit"
        );
    }
    // The checkpoint format is read without the trainer.
    for reader in [
        "liploc-embed",
        "liploc-export",
        "liploc-checkpoint",
        "liploc-localize",
    ] {
        assert!(!reachable(&g, reader).contains("liploc-train"), "{reader}");
    }
    // Retrieval and evaluation build without the model (and so without burn).
    for light in [
        "liploc-retrieve",
        "liploc-search",
        "liploc-evaluate",
        "liploc-cli",
        "liploc-core",
    ] {
        assert!(!reachable(&g, light).contains("liploc-model"), "{light}");
    }
}

#[test]
fn the_parser_sees_dependencies_and_only_them() {
    let g = graph();
    let embed = &g["liploc-embed"];
    assert!(embed.contains("liploc-checkpoint") && embed.contains("liploc-cli"));
    // testkit is a dev-dependency of embed: not in its normal dependencies.
    assert!(!embed.contains("liploc-testkit"));
    assert!(reachable(&g, "liploc-train").contains("liploc-core"));
}
