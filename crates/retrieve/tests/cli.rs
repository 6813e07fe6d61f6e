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
    let o = run(&["--sequence-length", "4", "--index", "ivf"], "h.topk");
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

/// `--index ivf`: with every cell probed, the exact search's rows; its index saved with
/// `--index-file` and read back (not rebuilt) by the next run, rebuilt for another
/// database.
#[test]
fn the_ivf_index_is_saved_and_reused() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    // Distinct vectors (the helper's repeat every 17 values): a sine pattern per frame.
    let write = |path: &Path, n: usize, seed: f32, modality| {
        let dim = 8;
        let mut e = Embeddings::read(&{
            emb(path, n, dim, "ck1", true, modality);
            path.to_path_buf()
        })
        .unwrap();
        e.vectors = (0..n * dim)
            .map(|i| ((i as f32) * 0.37 + seed).sin())
            .collect();
        e.write(path).unwrap();
    };
    write(&p("q"), 20, 0.5, Modality::Camera);
    write(&p("d"), 200, 1.5, Modality::Lidar);
    write(&p("d2"), 200, 2.5, Modality::Lidar);
    let run = |extra: &[&str], db: &str, out: &str| {
        Command::new(env!("CARGO_BIN_EXE_liploc-retrieve"))
            .args(["--query", p("q").to_str().unwrap(), "--k", "5"])
            .arg("--database")
            .arg(p(db))
            .arg("--out")
            .arg(p(out))
            .args(extra)
            .output()
            .unwrap()
    };
    let exact_run = run(&[], "d", "exact.topk");
    let log = String::from_utf8_lossy(&exact_run.stderr).to_string();
    // --index auto (the default): 20 queries in 200 frames are searched exactly, and it
    // says why.
    assert!(
        exact_run.status.success()
            && log.contains("--index auto: exact (20 queries over 200 entries"),
        "{log}"
    );
    let ivf = [
        "--index",
        "ivf",
        "--nlist",
        "8",
        "--nprobe",
        "8",
        "--index-file",
    ];
    let with_file = |file: &str| -> Vec<String> {
        ivf.iter()
            .map(|s| s.to_string())
            .chain([p(file).display().to_string()])
            .collect()
    };
    let args = with_file("d.ivf");
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let first = run(&args, "d", "ivf.topk");
    let log = String::from_utf8_lossy(&first.stderr).to_string();
    assert!(
        first.status.success() && log.contains("built an index of 8 cells"),
        "{log}"
    );
    let (exact, approx) = (
        TopK::read(&p("exact.topk")).unwrap(),
        TopK::read(&p("ivf.topk")).unwrap(),
    );
    assert_eq!(exact.index, approx.index);
    assert_eq!(approx.method, "ivf (nprobe 8)");
    // The index measured itself (20 queries are too few: on its own entries) and the
    // estimate is in the summary and the provenance.
    assert!(
        log.contains("IVF index: top-1 agreement with exact search 1.000")
            && log.contains("estimated on 100 map entries"),
        "{log}"
    );
    let measured = &approx.provenance.parameters["measured"];
    assert_eq!(measured["top1_agreement"], 1.0, "{measured}");
    assert_eq!(measured["nprobe"], 8, "{measured}");
    // A given setting below the target: a warning, even with --quiet.
    let few = run(
        &[
            "--index",
            "ivf",
            "--nlist",
            "8",
            "--nprobe",
            "1",
            "--target-agreement",
            "1",
            "--quiet",
        ],
        "d",
        "few.topk",
    );
    let log = String::from_utf8_lossy(&few.stderr).to_string();
    assert!(
        few.status.success()
            && log.starts_with("warning: the IVF index's estimated top-1 agreement")
            && log.contains("given --nprobe"),
        "{log}"
    );
    let again = run(&args, "d", "ivf2.topk");
    let log = String::from_utf8_lossy(&again.stderr).to_string();
    assert!(log.contains("read the saved index"), "{log}");
    assert_eq!(
        std::fs::read(p("ivf.topk")).unwrap(),
        std::fs::read(p("ivf2.topk")).unwrap()
    );
    // Another database through the same file: rebuilt, and its own rows.
    let other = run(&args, "d2", "other.topk");
    let log = String::from_utf8_lossy(&other.stderr).to_string();
    assert!(log.contains("rebuilding"), "{log}");
    assert!(run(&[], "d2", "exact2.topk").status.success());
    assert_eq!(
        TopK::read(&p("other.topk")).unwrap().index,
        TopK::read(&p("exact2.topk")).unwrap().index
    );
}
