//! From a tiny trained checkpoint to a report: embed both modalities, retrieve, evaluate
//! (the binary); the report's numbers equal a recount from the top-K file.

use liploc_core::embeddings::{Modality, TopK};
use liploc_core::names::Named;
use liploc_core::provenance::{hash_file, Provenance};
use liploc_embed::{embed, load_checkpoint, EmbedOptions};
use liploc_search::{search, Rows, Similarity};
use liploc_testkit::{frames_file, tiny_config, train_run};
use std::process::Command;

/// A top-K file of `nn`, recording the hashes of the two embeddings files it came from.
fn write_topk(
    path: &std::path::Path,
    nn: &liploc_search::Neighbours,
    query: &std::path::Path,
    database: &std::path::Path,
    similarity: &str,
) {
    TopK {
        queries: nn.index.len() / nn.k,
        k: nn.k,
        index: nn.index.clone(),
        score: nn.score.clone(),
        query_hash: hash_file(query).unwrap(),
        database_hash: hash_file(database).unwrap(),
        similarity: similarity.into(),
        method: "exact".into(),
        exclude_self: false,
        provenance: Provenance::new("test", "0", serde_json::json!({})),
    }
    .write(path)
    .unwrap();
}

#[test]
fn checkpoint_to_report() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("f.mcap");
    frames_file(&frames, 40, 9, true);
    let mut cfg = tiny_config();
    (cfg.lr_camera, cfg.lr_lidar) = (1e-3, 1e-3);
    let run = dir.path().join("run");
    train_run(&cfg, std::slice::from_ref(&frames), &run);

    let device = Default::default();
    let ck =
        load_checkpoint::<liploc_model::CpuBackend>(&run, "model.safetensors", &device).unwrap();
    let mut paths = Vec::new();
    for modality in [Modality::Camera, Modality::Lidar] {
        let opts = EmbedOptions {
            modality,
            batch: 16,
            shard: None,
            allow_mismatch: false,
        };
        let e = embed(&ck, &frames, &opts, &device, |_| {}).unwrap();
        assert_eq!(e.len(), 40);
        assert!(e.normalized);
        let p = dir
            .path()
            .join(format!("{}.emb.safetensors", modality.name()));
        e.write(&p).unwrap();
        paths.push((p, e));
    }
    let (cam, lid) = (&paths[0].1, &paths[1].1);
    let k = 5;
    let nn = search(
        Rows {
            data: &cam.vectors,
            dim: cam.dim,
        },
        Rows {
            data: &lid.vectors,
            dim: lid.dim,
        },
        k,
        Similarity::Cosine,
        None,
        None,
    );
    let topk_path = dir.path().join("t.topk.safetensors");
    write_topk(&topk_path, &nn, &paths[0].0, &paths[1].0, "cosine");

    let out = dir.path().join("report");
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-evaluate"))
        .args([
            "--topk",
            topk_path.to_str().unwrap(),
            "--query",
            paths[0].0.to_str().unwrap(),
            "--database",
            paths[1].0.to_str().unwrap(),
        ])
        .args([
            "--out",
            out.to_str().unwrap(),
            "--threshold",
            "15",
            "--query-frames",
            frames.to_str().unwrap(),
            "--database-frames",
            frames.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["format"], "liploc.report/1");
    assert_eq!(report["directions"][0]["direction"], "2D->3D");
    // Recount: frames are 10 m apart along z, so within 15 m means the same frame or a neighbour.
    let recall = report["directions"][0]["recall"]["recall"]
        .as_array()
        .unwrap();
    for kk in 1..=k {
        let hits = (0..40)
            .filter(|&q| {
                nn.index[q * k..q * k + kk]
                    .iter()
                    .any(|&r| (r - q as i64).abs() <= 1)
            })
            .count();
        assert!(
            (recall[kk - 1].as_f64().unwrap() - hits as f64 / 40.0).abs() < 1e-12,
            "recall@{kk}"
        );
    }
    for f in ["report.md", "recall.svg", "strip.png"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // The plot says what it shows: both axes, the threshold and the chance curve.
    let svg = std::fs::read_to_string(out.join("recall.svg")).unwrap();
    for text in [
        "K (top retrievals considered)",
        "recall (share of queries)",
        "2D-&gt;3D, within 15 m",
        "chance (random order)",
    ] {
        assert!(svg.contains(text), "recall.svg lacks {text:?}");
    }
    // The strip: 5 rows, each tile with its label under it.
    let strip = image::open(out.join("strip.png")).unwrap().to_rgb8();
    assert_eq!(strip.height(), 5 * (120 + 4 + 10 + 6) + 6);
    // --out pointing at a folder that is not a report is refused and left as it was; a
    // previous report is replaced whole.
    let evaluate_into = |out: &std::path::Path| {
        Command::new(env!("CARGO_BIN_EXE_liploc-evaluate"))
            .args(["--topk", topk_path.to_str().unwrap()])
            .args(["--query", paths[0].0.to_str().unwrap()])
            .args(["--database", paths[1].0.to_str().unwrap(), "-q"])
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let notes_dir = dir.path().join("reports");
    std::fs::create_dir_all(&notes_dir).unwrap();
    std::fs::write(notes_dir.join("notes.txt"), "keep me").unwrap();
    let o = evaluate_into(&notes_dir);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("not a liploc report"), "{err}");
    assert_eq!(
        std::fs::read_to_string(notes_dir.join("notes.txt")).unwrap(),
        "keep me"
    );
    assert!(!notes_dir.join("report.json").exists());
    std::fs::write(out.join("stale.txt"), "from before").unwrap();
    let o = evaluate_into(&out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.join("report.json").is_file() && !out.join("stale.txt").exists());
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");

    // Mismatched files are refused and leave no report behind.
    let bad = dir.path().join("bad-report");
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-evaluate"))
        .args([
            "--topk",
            topk_path.to_str().unwrap(),
            "--query",
            paths[1].0.to_str().unwrap(),
            "--database",
            paths[0].0.to_str().unwrap(),
        ])
        .args(["--out", bad.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("not computed from"));
    assert!(!bad.exists());

    // Queries and database of different datasets are refused unless allowed.
    let mut other = liploc_core::embeddings::Embeddings::read(&paths[1].0).unwrap();
    other.dataset = "kitti360".into();
    let other_path = dir.path().join("other.emb.safetensors");
    other.write(&other_path).unwrap();
    let mixed_topk = dir.path().join("mixed.topk.safetensors");
    write_topk(&mixed_topk, &nn, &paths[0].0, &other_path, "cosine");
    let mixed = |allow: bool, out: &std::path::Path| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_liploc-evaluate"));
        c.arg("--topk")
            .arg(&mixed_topk)
            .arg("--query")
            .arg(&paths[0].0);
        c.arg("--database")
            .arg(&other_path)
            .arg("--out")
            .arg(out)
            .arg("-q");
        if allow {
            c.arg("--allow-mixed-datasets");
        }
        c.output().unwrap()
    };
    let o = mixed(false, &dir.path().join("mixed"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("kitti360") && err.contains("--allow-mixed-datasets"),
        "{err}"
    );
    assert!(mixed(true, &dir.path().join("mixed")).status.success());

    // The release's scoring from a dot-product top-K: recall with translation y and z
    // (here equal to the ground plane's, the frames lying along z at x = y = 0).
    let dot = search(
        Rows {
            data: &cam.vectors,
            dim: cam.dim,
        },
        Rows {
            data: &lid.vectors,
            dim: lid.dim,
        },
        k,
        Similarity::Dot,
        None,
        None,
    );
    let dot_path = dir.path().join("dot.topk.safetensors");
    write_topk(&dot_path, &dot, &paths[0].0, &paths[1].0, "dot");
    let release_out = dir.path().join("release-report");
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-evaluate"))
        .arg("--topk")
        .arg(&topk_path)
        .arg("--query")
        .arg(&paths[0].0)
        .arg("--database")
        .arg(&paths[1].0)
        .arg("--release-topk")
        .arg(&dot_path)
        .arg("--threshold")
        .arg("15")
        .arg("--out")
        .arg(&release_out)
        .arg("-q")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(release_out.join("report.json")).unwrap())
            .unwrap();
    let rr = r["directions"][0]["release_recall"]["recall"]
        .as_array()
        .unwrap();
    for kk in 1..=k {
        let hits = (0..40)
            .filter(|&q| {
                dot.index[q * k..q * k + kk]
                    .iter()
                    .any(|&r| (r - q as i64).abs() <= 1)
            })
            .count();
        assert!(
            (rr[kk - 1].as_f64().unwrap() - hits as f64 / 40.0).abs() < 1e-12,
            "release recall@{kk}"
        );
    }
    // The topk given as the release's must be a dot-product one.
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-evaluate"))
        .arg("--topk")
        .arg(&topk_path)
        .arg("--query")
        .arg(&paths[0].0)
        .arg("--database")
        .arg(&paths[1].0)
        .arg("--release-topk")
        .arg(&topk_path)
        .arg("--out")
        .arg(dir.path().join("never"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--similarity dot"));
}

/// A missing input: one line naming the flag, then the file with its cause, once.
#[test]
fn a_missing_input_names_its_flag_and_file_once() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing");
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-evaluate"))
        .arg("--topk")
        .arg(missing.join("t.safetensors"))
        .arg("--query")
        .arg(missing.join("q.safetensors"))
        .arg("--database")
        .arg(missing.join("d.safetensors"))
        .arg("--out")
        .arg(dir.path().join("report"))
        .output()
        .unwrap();
    liploc_cli::assert_error(
        &o,
        "liploc-evaluate",
        &format!(
            "--topk: {}: No such file or directory (os error 2)",
            missing.join("t.safetensors").display()
        ),
    );
}
