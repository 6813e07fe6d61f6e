//! Rules of the code as a reader meets it, read from every crate's `src/`: each `unsafe fn`
//! states its contract (a `# Safety` section), SIMD intrinsics live in the kernels crate
//! (and search's score kernel) alone, no crate grows past 4,000 lines, and no two modules
//! of one crate import each other, directly or around a circle.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn crates_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Each crate folder's name and its `src/` files.
fn sources() -> Vec<(String, Vec<PathBuf>)> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(crates_dir()).unwrap().flatten() {
        let src = entry.path().join("src");
        if src.is_dir() {
            let mut files = liploc_repo_checks::rust_files(&src);
            files.sort();
            out.push((entry.file_name().to_string_lossy().into_owned(), files));
        }
    }
    out.sort();
    assert!(out.len() >= 20, "found only {} crates", out.len());
    out
}

/// The lines of `text` that declare an `unsafe fn` without a `# Safety` section in the doc
/// comment above them (attributes may stand between).
fn undocumented_unsafe_fns(text: &str) -> Vec<usize> {
    let lines: Vec<&str> = text.lines().collect();
    let mut found = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        let code = line.split("//").next().unwrap_or("");
        if !code.contains("unsafe fn ") {
            continue;
        }
        let mut j = i;
        let mut documented = false;
        while j > 0 {
            j -= 1;
            let above = lines[j].trim();
            if above.starts_with("#[") || above.starts_with("#![") {
                continue;
            }
            if !above.starts_with("///") {
                break;
            }
            if above.trim_start_matches('/').trim() == "# Safety" {
                documented = true;
            }
        }
        if !documented {
            found.push(i + 1);
        }
    }
    found
}

#[test]
fn the_safety_rule_sees_a_missing_contract() {
    let ok = "/// Adds.\n///\n/// # Safety\n/// `p` is valid.\n#[inline]\nunsafe fn f(p: *const u8) {}\n";
    assert!(undocumented_unsafe_fns(ok).is_empty());
    let missing = "/// Adds.\n#[inline]\npub(crate) unsafe fn f(p: *const u8) {}\n// unsafe fn in a comment\nunsafe fn g() {}\n";
    assert_eq!(undocumented_unsafe_fns(missing), vec![3, 5]);
}

#[test]
fn every_unsafe_fn_states_its_safety_contract() {
    let mut found = Vec::new();
    let mut seen = 0;
    for (_, files) in sources() {
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap();
            seen += text.matches("unsafe fn ").count();
            for line in undocumented_unsafe_fns(&text) {
                found.push(format!("{}:{line}", f.display()));
            }
        }
    }
    assert!(seen >= 3, "found only {seen} unsafe fns");
    assert!(
        found.is_empty(),
        "unsafe fn without a `# Safety` section:\n{}",
        found.join("\n")
    );
}

#[test]
fn simd_intrinsics_live_in_the_kernels_alone() {
    let mut found = Vec::new();
    for (krate, files) in sources() {
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap();
            let simd = text.contains("arch::x86_64") || text.contains("arch::aarch64");
            let allowed = krate == "kernels" || f.ends_with("search/src/kernel.rs");
            if simd && !allowed {
                found.push(f.display().to_string());
            }
        }
    }
    assert!(
        found.is_empty(),
        "SIMD intrinsics outside the kernels: {found:?}"
    );
}

#[test]
fn no_crate_is_over_4000_lines() {
    let mut sizes = BTreeMap::new();
    for (krate, files) in sources() {
        let lines: usize = files
            .iter()
            .map(|f| std::fs::read_to_string(f).unwrap().lines().count())
            .sum();
        sizes.insert(krate, lines);
    }
    assert!(sizes["model"] > 1000, "{sizes:?}");
    let large: Vec<_> = sizes.iter().filter(|(_, &n)| n > 4000).collect();
    assert!(large.is_empty(), "crates over 4,000 lines: {large:?}");
}

/// A crate's top-level modules (`src/x.rs` or `src/x/`) and the ones each imports by
/// `crate::y` (anywhere in its files, tests included: a test's import is a dependency).
fn module_imports(files: &[PathBuf], src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in files {
        let rel = f.strip_prefix(src).unwrap();
        let first = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy();
        let module = first.trim_end_matches(".rs").to_string();
        if module == "lib" || module == "main" {
            continue;
        }
        // Code only: a comment that names another module imports nothing.
        let text: String = std::fs::read_to_string(f)
            .unwrap()
            .lines()
            .map(|l| l.split("//").next().unwrap_or(""))
            .collect::<Vec<_>>()
            .join("\n");
        let deps = g.entry(module.clone()).or_default();
        for (at, _) in text.match_indices("crate::") {
            let before = &text[..at];
            // `$crate::` is a macro's own path; `some_crate::` is another name.
            if before.ends_with('$') || before.ends_with('_') {
                continue;
            }
            let name: String = text[at + 7..]
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            if !name.is_empty() && name != module && name.chars().next().unwrap().is_lowercase() {
                deps.insert(name);
            }
        }
    }
    g
}

/// A circle of imports in `g`, if there is one.
fn circle(g: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        g: &BTreeMap<String, BTreeSet<String>>,
        node: &str,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(at) = path.iter().position(|p| p == node) {
            let mut c = path[at..].to_vec();
            c.push(node.to_string());
            return Some(c);
        }
        if done.contains(node) {
            return None;
        }
        path.push(node.to_string());
        for next in g.get(node).into_iter().flatten() {
            if let Some(c) = visit(g, next, path, done) {
                return Some(c);
            }
        }
        path.pop();
        done.insert(node.to_string());
        None
    }
    let mut done = BTreeSet::new();
    g.keys()
        .find_map(|start| visit(g, start, &mut Vec::new(), &mut done))
}

#[test]
fn the_circle_rule_sees_a_circle() {
    let g = |edges: &[(&str, &str)]| {
        let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for (a, b) in edges {
            g.entry(a.to_string()).or_default().insert(b.to_string());
        }
        g
    };
    assert_eq!(circle(&g(&[("a", "b"), ("b", "c"), ("a", "c")])), None);
    let c = circle(&g(&[("a", "b"), ("b", "c"), ("c", "a")])).unwrap();
    assert_eq!(c.len(), 4);
    assert_eq!(c.first(), c.last());
}

#[test]
fn no_two_modules_of_a_crate_import_each_other() {
    let mut found = Vec::new();
    for (krate, files) in sources() {
        let src = crates_dir().join(&krate).join("src");
        let g = module_imports(&files, &src);
        if let Some(c) = circle(&g) {
            found.push(format!("{krate}: {}", c.join(" -> ")));
        }
    }
    assert!(found.is_empty(), "import circles:\n{}", found.join("\n"));
}
