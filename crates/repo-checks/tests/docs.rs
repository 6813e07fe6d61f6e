//! The documents say what is: ARCHITECTURE.md's crate graph is the one cargo resolves
//! (`cargo metadata`), the README stays a README (at most 250 lines, history in
//! CHANGELOG.md), and every relative link in the README and docs/ leads to a file.

use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Each workspace crate (without the `liploc-` prefix) and the workspace crates among its
/// normal dependencies, as `cargo metadata` reports them.
fn metadata_graph() -> BTreeMap<String, BTreeSet<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args([
            "metadata",
            "--no-deps",
            "--format-version",
            "1",
            "--offline",
        ])
        .current_dir(repo())
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: Value = serde_json::from_slice(&out.stdout).unwrap();
    let short = |n: &str| n.trim_start_matches("liploc-").to_string();
    let mut g = BTreeMap::new();
    for p in meta["packages"].as_array().unwrap() {
        let deps = p["dependencies"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| d["kind"].is_null() && d["path"].is_string())
            .map(|d| short(d["name"].as_str().unwrap()))
            .collect();
        g.insert(short(p["name"].as_str().unwrap()), deps);
    }
    g
}

/// The graph in ARCHITECTURE.md: the lines `crate: dep, dep` (or `crate: -`) of the block
/// after the "crate graph" marker.
fn documented_graph(text: &str) -> BTreeMap<String, BTreeSet<String>> {
    let start = text
        .find("<!-- crate graph -->")
        .expect("ARCHITECTURE.md marks its crate graph");
    let block = text[start..].split("```").nth(1).expect("a code block");
    block
        .lines()
        .filter_map(|l| l.split_once(':'))
        .map(|(name, deps)| {
            let deps = deps
                .split(',')
                .map(|d| d.trim().to_string())
                .filter(|d| !d.is_empty() && d != "-")
                .collect();
            (name.trim().to_string(), deps)
        })
        .collect()
}

/// The block as it should read: crates in layers (each after everything it depends on),
/// alphabetical within a layer.
fn render(g: &BTreeMap<String, BTreeSet<String>>) -> String {
    let mut depth: BTreeMap<&str, usize> = BTreeMap::new();
    while depth.len() < g.len() {
        for (name, deps) in g {
            if !depth.contains_key(name.as_str())
                && deps.iter().all(|d| depth.contains_key(d.as_str()))
            {
                let d = deps
                    .iter()
                    .map(|d| depth[d.as_str()] + 1)
                    .max()
                    .unwrap_or(0);
                depth.insert(name, d);
            }
        }
    }
    let mut order: Vec<_> = g.keys().collect();
    order.sort_by_key(|n| (depth[n.as_str()], n.as_str()));
    order
        .iter()
        .map(|n| {
            let deps: Vec<_> = g[n.as_str()].iter().map(String::as_str).collect();
            let deps = if deps.is_empty() {
                "-".to_string()
            } else {
                deps.join(", ")
            };
            format!("{n}: {deps}\n")
        })
        .collect()
}

#[test]
fn the_graph_parser_reads_names_and_dependencies() {
    let text = "x\n<!-- crate graph -->\n```\ncore: io\nio: -\n```\n";
    let g = documented_graph(text);
    assert_eq!(g["core"], BTreeSet::from(["io".to_string()]));
    assert!(g["io"].is_empty());
    assert_eq!(render(&g), "io: -\ncore: io\n");
}

#[test]
fn architecture_shows_the_crate_graph_cargo_resolves() {
    let actual = metadata_graph();
    assert!(actual.len() >= 20, "{actual:?}");
    assert!(actual["embed"].contains("checkpoint"));
    let text = std::fs::read_to_string(repo().join("ARCHITECTURE.md")).unwrap();
    let documented = documented_graph(&text);
    assert!(
        documented == actual,
        "ARCHITECTURE.md's crate graph differs from cargo's; it should read:\n{}",
        render(&actual)
    );
}

#[test]
fn the_readme_is_short_and_history_has_its_own_file() {
    let readme = std::fs::read_to_string(repo().join("README.md")).unwrap();
    let lines = readme.lines().count();
    assert!(lines <= 250, "README.md has {lines} lines (at most 250)");
    assert!(readme.contains("make demo") && readme.contains("make test"));
    let changelog = std::fs::read_to_string(repo().join("CHANGELOG.md")).unwrap();
    assert!(changelog.starts_with("# Changelog"));
}

/// The relative link targets of a markdown text (`](target)`, anchors and web links left
/// out).
fn relative_links(text: &str) -> Vec<String> {
    text.split("](")
        .skip(1)
        .filter_map(|rest| rest.split(')').next())
        .map(|t| t.split('#').next().unwrap_or("").to_string())
        .filter(|t| !t.is_empty() && !t.contains("://") && !t.starts_with("mailto:"))
        .collect()
}

fn markdown_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let p = entry.path();
        if p.is_dir() {
            markdown_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "md") {
            out.push(p);
        }
    }
}

#[test]
fn every_relative_link_leads_to_a_file() {
    assert_eq!(
        relative_links("[a](docs/x.md) [b](https://e.org) [c](#top) [d](y.md#part)"),
        vec!["docs/x.md", "y.md"]
    );
    let root = repo();
    let mut files = vec![
        root.join("README.md"),
        root.join("ARCHITECTURE.md"),
        root.join("CHANGELOG.md"),
    ];
    markdown_files(&root.join("docs"), &mut files);
    let mut broken = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        for link in relative_links(&text) {
            if !f.parent().unwrap().join(&link).exists() {
                broken.push(format!("{}: {link}", f.display()));
            }
        }
    }
    assert!(broken.is_empty(), "broken links:\n{}", broken.join("\n"));
}
