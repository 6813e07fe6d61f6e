//! The data manifests follow `liploc.manifest/1`, and the cluster scripts parse and call
//! only the stage programs.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn manifests() -> Vec<(PathBuf, serde_json::Value)> {
    let mut out: Vec<_> = std::fs::read_dir(repo().join("data-manifests"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .map(|p| {
            let v = serde_json::from_str(&std::fs::read_to_string(&p).unwrap())
                .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            (p, v)
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

#[test]
fn every_manifest_follows_the_schema() {
    let all = manifests();
    assert!(all.len() >= 20, "only {} manifests", all.len());
    let models = [
        "vit_small_patch16_224",
        "vit_base_patch16_224",
        "resnet50",
        "resnet101",
        "vit_demo",
        "vit_micro",
        "resnet_nano",
        "resnet_micro",
    ];
    for (p, m) in &all {
        let name = p.file_stem().unwrap().to_str().unwrap();
        assert_eq!(m["format"], "liploc.manifest/1", "{name}");
        assert_eq!(m["name"], name, "{name}: name and file name differ");
        for k in [
            "description",
            "dataset",
            "train_sequences",
            "eval",
            "preprocess",
            "model",
            "train",
            "protocol",
        ] {
            assert!(!m[k].is_null(), "{name}: missing {k}");
        }
        assert!(
            models.contains(&m["model"].as_str().unwrap()),
            "{name}: unknown model"
        );
        let kind = m["dataset"]["kind"].as_str().unwrap();
        if kind == "synthetic" {
            let drives = m["synth"]["drives"].as_object().unwrap();
            for e in m["eval"].as_array().unwrap() {
                for k in ["query", "database"] {
                    assert!(
                        drives.contains_key(e[k].as_str().unwrap()),
                        "{name}: eval {k} has no drive"
                    );
                }
            }
        } else {
            assert!(
                m["dataset"]["root_var"]
                    .as_str()
                    .unwrap()
                    .ends_with("_ROOT"),
                "{name}"
            );
        }
        for e in m["eval"].as_array().unwrap() {
            if let Some(r) = e["reference"].as_array() {
                assert_eq!(r.len(), 3, "{name}: reference is [R@1, R@5, R@20]");
            }
        }
    }
    // The paper's experiments are all there, with their reference numbers.
    let get = |n: &str| {
        all.iter()
            .find(|(p, _)| p.file_stem().unwrap() == n)
            .map(|(_, m)| m.clone())
            .unwrap_or_else(|| panic!("no {n}"))
    };
    assert_eq!(
        get("exp_large")["train_sequences"],
        serde_json::json!(["03", "04", "05", "06", "07"])
    );
    assert_eq!(
        get("exp_largest")["train_sequences"]
            .as_array()
            .unwrap()
            .len(),
        18
    );
    assert_eq!(get("exp_largest")["eval"][0]["reference"][0], 0.805);
    assert_eq!(
        get("exp_360")["eval"][0]["reference"],
        serde_json::json!([0.686, 0.868, 0.966])
    );
    assert_eq!(
        get("exp_larger_threshold_50")["preprocess"]["distance_threshold_m"],
        50
    );
    assert_eq!(get("exp_larger_triplet")["train"]["loss"], "triplet");
    for n in [
        "exp_larger",
        "exp_largest_resnet50",
        "exp_larger_batched",
        "exp_zeroshot_360",
        "exp_combined",
        "exp_fewshot_360",
        "synth_known_small",
        "synth_unseen_small",
        "synth_zeroshot_suburb",
    ] {
        get(n);
    }
    assert_eq!(
        get("synth_fisheye")["cameras"],
        serde_json::json!(["perspective", "fisheye-release", "fisheye-calibrated"])
    );
}

#[test]
fn a_manifest_with_cameras_runs_once_per_camera_from_one_world() {
    let o = Command::new("python3")
        .arg(repo().join("scripts/manifest.py"))
        .arg("mk")
        .arg(repo().join("data-manifests/synth_fisheye.json"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mk = String::from_utf8_lossy(&o.stdout);
    // Each drive is rendered once, with its fisheye cameras, and preprocessed per camera.
    assert_eq!(mk.matches("liploc-synth --out").count(), 3, "{mk}");
    assert_eq!(mk.matches("--fisheye --fisheye-scale 0.2").count(), 3);
    for (camera, flag) in [
        ("perspective", ""),
        ("fisheye-release", " --camera fisheye-release"),
        ("fisheye-calibrated", " --camera fisheye-calibrated"),
    ] {
        let frames = format!("--out work/synth_fisheye/{camera}/frames/0.mcap");
        let line = mk
            .lines()
            .find(|l| l.contains(&frames))
            .unwrap_or_else(|| panic!("{frames}"));
        assert!(line.contains(&format!("antialias{flag} --out")), "{line}");
        assert!(
            mk.contains(&format!("--out work/synth_fisheye/{camera}/run ")),
            "{camera}"
        );
        assert!(
            mk.contains(&format!("--name \"synth_fisheye ({camera})\"")),
            "{camera}"
        );
    }
    let table = mk
        .lines()
        .find(|l| l.contains("liploc-evaluate table"))
        .unwrap();
    assert_eq!(table.matches("/reports/").count(), 6, "{table}");
    // A fisheye camera needs the KITTI-360 layout and rendered fisheye images.
    let dir = std::env::temp_dir().join(format!("liploc-harness-cameras-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(repo().join("data-manifests/synth_fisheye.json")).unwrap(),
    )
    .unwrap();
    m["synth"].as_object_mut().unwrap().remove("fisheye_scale");
    let p = dir.join("synth_fisheye.json");
    std::fs::write(&p, m.to_string()).unwrap();
    let o = Command::new("python3")
        .arg(repo().join("scripts/manifest.py"))
        .args(["check", p.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("fisheye_scale"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_python_checker_and_generator_accept_every_manifest() {
    let o = Command::new("python3")
        .arg(repo().join("scripts/manifest.py"))
        .arg("check")
        .args(manifests().iter().map(|m| m.0.clone()))
        .output();
    // python3 is a documented requirement (README, Install): its absence fails.
    let o = o.unwrap_or_else(|e| panic!("python3 is needed for this check (README: Install): {e}"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for (p, _) in manifests() {
        let o = Command::new("python3")
            .arg(repo().join("scripts/manifest.py"))
            .arg("mk")
            .arg(&p)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{}: {}",
            p.display(),
            String::from_utf8_lossy(&o.stderr)
        );
        let mk = String::from_utf8_lossy(&o.stdout);
        assert!(
            mk.contains("/table.md:") && mk.contains("liploc-train"),
            "{}",
            p.display()
        );
        // A changed run starts over, and the marker records the inputs it was made from.
        assert!(
            mk.contains("--force") && mk.contains("manifest.py inputs") && mk.contains("train-key"),
            "{}",
            p.display()
        );
        let release =
            serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(&p).unwrap())
                .unwrap()["recipe"]
                == "release";
        assert_eq!(
            mk.contains("--release-topk"),
            release,
            "{}: release scoring",
            p.display()
        );
        assert!(
            !mk.contains("--camera-input ") && !mk.contains("--frames 1"),
            "{}",
            p.display()
        );
        // Each fused length of the manifest is a retrieval and a report of its own.
        let lengths =
            serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(&p).unwrap())
                .unwrap()["sequence_lengths"]
                .as_array()
                .cloned()
                .unwrap_or_default();
        for l in &lengths {
            let flag = format!("--sequence-length {l} ");
            let report = format!(".seq{l}/report.json:");
            assert!(
                mk.contains(&flag) && mk.contains(&report),
                "{}: length {l}",
                p.display()
            );
        }
        assert_eq!(
            lengths.is_empty(),
            !mk.contains("--sequence-length"),
            "{}",
            p.display()
        );
    }
    // The marker's inputs come from a run's config.json.
    let run = tempfile_dir();
    std::fs::write(
        run.join("config.json"),
        r#"{"format": "liploc.checkpoint/1", "inputs": [{"path": "f.mcap", "blake3": "ab12"}]}"#,
    )
    .unwrap();
    let o = Command::new("python3")
        .arg(repo().join("scripts/manifest.py"))
        .arg("inputs")
        .arg(&run)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(String::from_utf8_lossy(&o.stdout), "ab12  f.mcap\n");
    std::fs::remove_dir_all(&run).unwrap();
}

fn tempfile_dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("liploc-harness-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn cluster_scripts_parse_and_call_only_stage_programs() {
    let script = repo().join("scripts/cluster/slurm-array.sh");
    let o = Command::new("bash")
        .arg("-n")
        .arg(&script)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&script).unwrap();
    for stage in [
        "liploc-preprocess",
        "liploc-train",
        "liploc-embed",
        "liploc-retrieve",
        "liploc-evaluate",
    ] {
        assert!(
            text.contains(stage),
            "{stage} missing from the Slurm script"
        );
    }
    assert!(text.contains("--shard \"$SHARD/$SHARDS\"") && text.contains("--array="));
    let o = Command::new("bash")
        .arg("-n")
        .arg(repo().join("scripts/demo.sh"))
        .output()
        .unwrap();
    assert!(o.status.success());
    let job =
        std::fs::read_to_string(repo().join("scripts/cluster/k8s-preprocess-job.yaml")).unwrap();
    assert!(
        job.contains("completionMode: Indexed")
            && job.contains("JOB_COMPLETION_INDEX")
            && job.contains("liploc-preprocess")
    );
}

/// The device script and the PyTorch-side scripts at least parse, and the device script
/// uses only what `make gpu-carry` puts in its carry folder.
#[test]
fn gpu_and_torch_scripts_parse() {
    let gpu = repo().join("scripts/gpu/check.sh");
    let o = Command::new("bash").arg("-n").arg(&gpu).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&gpu).unwrap();
    let makefile = std::fs::read_to_string(repo().join("Makefile")).unwrap();
    for carried in ["liploc-train.xz", "train_step.xz", "frames.mcap"] {
        assert!(text.contains(carried.trim_end_matches(".xz")), "{carried}");
        assert!(
            makefile.contains(carried),
            "make gpu-carry does not make {carried}"
        );
    }
    let scripts = [
        "scripts/torch-parity/check.py",
        "scripts/torch-parity/bench_step.py",
    ];
    let code = "import ast, sys\nfor p in sys.argv[1:]:\n    ast.parse(open(p).read(), p)\n";
    let o = match Command::new("python3")
        .arg("-c")
        .arg(code)
        .args(scripts.iter().map(|s| repo().join(s)))
        .output()
    {
        Ok(o) => o,
        // python3 is a documented requirement (README, Install): its absence fails.
        Err(e) => panic!("python3 is needed for this check (README: Install): {e}"),
    };
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}
