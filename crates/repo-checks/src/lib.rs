//! Checks of the repository itself (tests in `tests/`: the data manifests, the cluster
//! scripts, the crate layering), and the workspace's crate graph read from its Cargo.toml
//! files, which the layering test and the fault harness's staleness check share.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// One workspace crate: its folder and the liploc crates in its `[dependencies]` (not dev
/// or build).
#[derive(Debug, Clone)]
pub struct CrateNode {
    pub dir: PathBuf,
    pub deps: BTreeSet<String>,
}

/// Package name -> [`CrateNode`], for every crate folder under `crates`.
pub fn crate_graph(crates: &Path) -> BTreeMap<String, CrateNode> {
    let mut g = BTreeMap::new();
    for entry in std::fs::read_dir(crates).expect("the crates folder") {
        let dir = entry.expect("a folder entry").path();
        let Ok(text) = std::fs::read_to_string(dir.join("Cargo.toml")) else {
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
        g.insert(name.expect("a package name"), CrateNode { dir, deps });
    }
    g
}

/// Every crate `from` depends on, directly or through others (not `from` itself).
pub fn reachable(g: &BTreeMap<String, CrateNode>, from: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut todo = vec![from.to_string()];
    while let Some(c) = todo.pop() {
        for d in g.get(&c).into_iter().flat_map(|n| &n.deps) {
            if seen.insert(d.clone()) {
                todo.push(d.clone());
            }
        }
    }
    seen
}

/// Every `.rs` file below `dir`, in no particular order.
pub fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for entry in std::fs::read_dir(&d).expect("a readable folder").flatten() {
            let p = entry.path();
            if p.is_dir() {
                todo.push(p);
            } else if p.extension().is_some_and(|e| e == "rs") {
                out.push(p);
            }
        }
    }
    out
}
