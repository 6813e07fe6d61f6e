//! liploc-retrieve on embedding files made here: a correct run, and each bad input
//! refused with nothing written.

use liploc_core::embeddings::{Embeddings, Modality, TopK};
use liploc_core::provenance::Provenance;
use std::path::Path;
use std::process::Command;

fn emb(path: &Path, n: usize, dim: usize, checkpoint: &str, posed: bool, modality: Modality) {
    Embeddings {
        modality,
        dataset: "kitti".into(),
        sequence: "08".into(),
        dim,
        vectors: (0..n * dim).map(|i| ((i * 31 % 17) as f32) - 8.0).collect(),
        frames: (0..n as i64).collect(),
        positions: (0..n)
            .map(|i| {
                if posed {
                    [i as f64, 0.0, 0.0]
                } else {
                    [f64::NAN; 3]
                }
            })
            .collect(),
        normalized: true,
        ground_axes: [0, 2],
        checkpoint_hash: checkpoint.into(),
        frames_hashes: vec!["f".into()],
        provenance: Provenance::new("test", "0", serde_json::json!({})),
    }
    .write(path)
    .unwrap();
}

fn retrieve(q: &Path, d: &Path, k: &str, out: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_liploc-retrieve"))
        .args([
            "--query",
            q.to_str().unwrap(),
            "--database",
            d.to_str().unwrap(),
            "--k",
            k,
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap()
}

#[test]
fn runs_and_refuses_bad_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    emb(&p("q"), 10, 8, "ck1", true, Modality::Camera);
    emb(&p("d"), 30, 8, "ck1", true, Modality::Lidar);
    emb(&p("d4"), 30, 4, "ck1", true, Modality::Lidar);
    emb(&p("other"), 30, 8, "ck2", true, Modality::Lidar);
    emb(&p("noposes"), 30, 8, "ck1", false, Modality::Lidar);

    let o = retrieve(&p("q"), &p("d"), "5", &p("ok.topk"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t = TopK::read(&p("ok.topk")).unwrap();
    assert_eq!((t.queries, t.k, t.index.len()), (10, 5, 50));
    assert_eq!(t.similarity, "cosine");

    // Bad files exit 1; a request that does not fit the data (k above the map) exits 2.
    for (db, k, needle, code) in [
        ("d4", "5", "8-d embeddings but", 1),
        ("other", "5", "ck1 vs ck2", 1),
        ("d", "31", "larger than the database", 2),
        ("noposes", "5", "no frame with a pose", 1),
        ("ok.topk", "5", "expected format liploc.embeddings/1", 1),
    ] {
        let out = p(&format!("bad-{db}.topk"));
        let o = retrieve(&p("q"), &p(db), k, &out);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(code), "{db}: {err}");
        assert!(err.contains(needle), "{db}: '{needle}' not in {err}");
        assert!(!out.exists(), "{db}: output written");
    }
}

#[test]
fn sequence_fusion_through_the_binary() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    emb(&p("q"), 10, 8, "ck1", true, Modality::Camera);
    emb(&p("d"), 30, 8, "ck1", true, Modality::Lidar);
    let run = |extra: &[&str], out: &str| {
        Command::new(env!("CARGO_BIN_EXE_liploc-retrieve"))
            .arg("--query")
            .arg(p("q"))
            .arg("--database")
            .arg(p("d"))
            .args(["--k", "5", "-q"])
            .args(extra)
            .arg("--out")
            .arg(p(out))
            .output()
            .unwrap()
    };
    assert!(run(&["--sequence-length", "4"], "s.topk").status.success());
    let t = TopK::read(&p("s.topk")).unwrap();
    assert_eq!(t.method, "exact, sequence of 4");
    assert_eq!(t.provenance.parameters["sequence_length"], 4);
    // One frame is the plain search, byte for byte.
    assert!(run(&["--sequence-length", "1"], "one.topk")
        .status
        .success());
    assert!(run(&[], "plain.topk").status.success());
    assert_eq!(
        std::fs::read(p("one.topk")).unwrap(),
        std::fs::read(p("plain.topk")).unwrap()
    );
    let o = run(&["--sequence-length", "4", "--index", "hnsw"], "h.topk");
    assert_eq!(o.status.code(), Some(2));
    assert!(!p("h.topk").exists());
}

/// A missing input: one line naming the flag, then the file with its cause, once.
#[test]
fn a_missing_input_names_its_flag_and_file_once() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing");
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-retrieve"))
        .arg("--query")
        .arg(missing.join("q.safetensors"))
        .arg("--database")
        .arg(missing.join("d.safetensors"))
        .arg("--out")
        .arg(dir.path().join("topk.safetensors"))
        .output()
        .unwrap();
    liploc_cli::assert_error(
        &o,
        "liploc-retrieve",
        &format!(
            "--query: {}: No such file or directory (os error 2)",
            missing.join("q.safetensors").display()
        ),
    );
}
