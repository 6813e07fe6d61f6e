//! The crate graph keeps its layers: no stage crate depends on another stage crate (in
//! normal dependencies), so reading a checkpoint never pulls in the trainer. Read from
//! the workspace's Cargo.toml files.

use liploc_repo_checks::{crate_graph, reachable, CrateNode};
use std::collections::BTreeMap;
use std::path::PathBuf;

const STAGES: [&str; 9] = [
    "liploc-preprocess",
    "liploc-import",
    "liploc-train",
    "liploc-export",
    "liploc-embed",
    "liploc-retrieve",
    "liploc-evaluate",
    "liploc-synth",
    "liploc-localize",
];

fn graph() -> BTreeMap<String, CrateNode> {
    crate_graph(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".."))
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
        "liploc-import",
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
    let embed = &g["liploc-embed"].deps;
    assert!(embed.contains("liploc-checkpoint") && embed.contains("liploc-cli"));
    // testkit is a dev-dependency of embed: not in its normal dependencies.
    assert!(!embed.contains("liploc-testkit"));
    assert!(reachable(&g, "liploc-train").contains("liploc-core"));
}
