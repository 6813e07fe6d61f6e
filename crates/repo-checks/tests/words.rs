//! What the binaries print for people is written in words: no line that a stage prints
//! (`println!`, `eprintln!`, a progress message) formats a value with Rust's `Debug`
//! (`{:?}`, `{x:?}`, `{:#?}`), which shows `Some(..)`, braces and field names. Read from
//! the sources of every crate's `src/`.

use std::path::PathBuf;

/// The format string of each `println!` / `eprintln!` in `text` (escapes dropped), with
/// the line number of the macro.
fn print_formats(text: &str) -> Vec<(usize, String)> {
    // `eprintln!(` ends in `println!(`: one search finds both.
    const MACRO: &str = "println!(";
    let mut out = Vec::new();
    let mut from = 0;
    while let Some(at) = text[from..].find(MACRO) {
        let start = from + at + MACRO.len();
        from = start;
        let Some(body) = text[start..].trim_start().strip_prefix('"') else {
            continue; // no literal first (a variable, or no arguments)
        };
        let mut literal = String::new();
        let mut chars = body.chars();
        while let Some(c) = chars.next() {
            match c {
                '\\' => {
                    chars.next();
                }
                '"' => break,
                c => literal.push(c),
            }
        }
        let line = text[..start].matches('\n').count() + 1;
        out.push((line, literal));
    }
    out
}

/// Whether a format string formats an argument with `Debug`.
fn uses_debug(format: &str) -> bool {
    let mut rest = format;
    while let Some(open) = rest.find('{') {
        let after = &rest[open + 1..];
        if let Some(stripped) = after.strip_prefix('{') {
            rest = stripped; // an escaped brace
            continue;
        }
        let Some(close) = after.find('}') else { break };
        let spec = &after[..close];
        if spec.ends_with('?') {
            return true;
        }
        rest = &after[close + 1..];
    }
    false
}

#[test]
fn the_rule_finds_debug_formatting() {
    assert!(uses_debug("{:?}") && uses_debug("a {x:?} b") && uses_debug("{:#?}"));
    assert!(!uses_debug("{} {x} {:.3} {{:?}}") && !uses_debug("no braces"));
    // `eprintln!` contains `println!(`: one search finds both kinds, in file order.
    let text = "fn f() {\n    eprintln!(\n        \"got {:?}\", x);\n    println!(\"{} \\\"{}\\\"\", a, b);\n}\n";
    assert_eq!(
        print_formats(text),
        vec![(2, "got {:?}".to_string()), (4, "{} {}".to_string())]
    );
}

#[test]
fn no_printed_line_formats_with_debug() {
    let crates = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut files = Vec::new();
    for entry in std::fs::read_dir(&crates).unwrap().flatten() {
        let src = entry.path().join("src");
        if src.is_dir() {
            files.extend(liploc_repo_checks::rust_files(&src));
        }
    }
    assert!(files.len() > 50, "found only {} source files", files.len());
    let mut found = Vec::new();
    let mut lines = 0;
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        for (line, format) in print_formats(&text) {
            lines += 1;
            if uses_debug(&format) {
                found.push(format!("{}:{line}: {format:?}", f.display()));
            }
        }
    }
    assert!(lines > 20, "found only {lines} printed lines");
    assert!(
        found.is_empty(),
        "Debug formatting in printed lines:\n{}",
        found.join("\n")
    );
}
