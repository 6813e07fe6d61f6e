//! The stage binaries the tests run: the ones `cargo test --workspace` builds beside the
//! test binary, checked to be newer than their sources.

use liploc_repo_checks::{crate_graph, reachable};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

/// target/<profile>, where cargo puts the stage binaries it builds for the workspace's
/// integration tests.
pub fn bin_dir() -> PathBuf {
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

/// Each binary exists and is newer than the sources of its crate and of every liploc
/// crate it depends on (read from the Cargo.toml files): `cargo test --workspace` relinks
/// whatever changed; a lone `cargo test -p` may not.
pub fn assert_fresh(binaries: &[&str]) {
    let bin = bin_dir();
    let graph = crate_graph(&Path::new(env!("CARGO_MANIFEST_DIR")).join(".."));
    for &name in binaries {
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
}
