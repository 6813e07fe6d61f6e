//! The binary on a test-made run: CPU embeddings are written, an unavailable device is
//! refused before anything is written.

use liploc_testkit::{frames_file, tiny_config, untrained_run};
use std::process::Command;

#[test]
fn embeds_on_the_cpu_and_refuses_an_unavailable_device() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("f.mcap");
    frames_file(&frames, 10, 3, true);
    let mut cfg = tiny_config();
    (cfg.batch_size, cfg.epochs) = (4, 1);
    let run = dir.path().join("run");
    untrained_run(&cfg, std::slice::from_ref(&frames), &run);

    let embed = |device: &str, out: &std::path::Path| {
        Command::new(env!("CARGO_BIN_EXE_liploc-embed"))
            .args(["--modality", "lidar", "--device", device, "-q"])
            .arg("--checkpoint")
            .arg(&run)
            .arg("--frames")
            .arg(&frames)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let out = dir.path().join("cpu.emb.safetensors");
    let o = embed("cpu", &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e = liploc_core::embeddings::Embeddings::read(&out).unwrap();
    assert_eq!((e.len(), e.dim), (10, 256));

    let cases: &[(&str, &str, i32)] = if cfg!(feature = "cuda") {
        &[("tpu", "unknown device", 2)]
    } else {
        // A device this build cannot use is a runtime error; an unknown name, a usage error.
        &[
            ("cuda", "built without CUDA", 1),
            ("tpu", "unknown device", 2),
        ]
    };
    for &(device, message, code) in cases {
        let out = dir.path().join(format!("{device}.emb.safetensors"));
        let o = embed(device, &out);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(code), "{err}");
        assert!(err.contains(message), "{err}");
        assert!(!out.exists());
    }
}

#[test]
fn a_shard_counts_its_own_frames() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("f.mcap");
    frames_file(&frames, 10, 3, true);
    let reader = liploc_core::frames::FramesReader::open(&frames).unwrap();
    assert_eq!(liploc_embed::frames_to_embed(&reader, None), 10);
    // Frames 1, 4, 7 of 0..10.
    assert_eq!(liploc_embed::frames_to_embed(&reader, Some((1, 3))), 3);
    assert_eq!(liploc_embed::frames_to_embed(&reader, Some((0, 3))), 4);
}

#[test]
fn a_map_of_two_drives_keeps_their_poses_and_drives() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    frames_file(&a, 6, 1, true);
    frames_file(&b, 4, 2, true);
    let mut cfg = tiny_config();
    (cfg.batch_size, cfg.epochs) = (4, 1);
    let run = dir.path().join("run");
    untrained_run(&cfg, std::slice::from_ref(&a), &run);
    let out = dir.path().join("town.map.safetensors");
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-embed"))
        .args(["map", "-q", "--checkpoint"])
        .arg(&run)
        .arg("--frames")
        .arg(&a)
        .arg(&b)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let map = liploc_core::map::Map::read(&out).unwrap();
    assert_eq!((map.len(), map.dim, map.drives.len()), (10, 256, 2));
    assert_eq!(map.drive_of, [vec![0; 6], vec![1; 4]].concat());
    assert_eq!(
        map.frames,
        [(0..6).collect::<Vec<i64>>(), (0..4).collect()].concat()
    );
    let reader = liploc_core::frames::FramesReader::open(&b).unwrap();
    let f3 = reader.frame(3).unwrap().pose.unwrap();
    for (x, y) in map.poses[9].unwrap().rows.iter().zip(&f3.rows) {
        assert!((x - y).abs() < 1e-12);
    }
    assert_eq!(
        map.checkpoint_hash,
        liploc_core::provenance::hash_file(&run.join("model.safetensors")).unwrap()
    );
    // The map's LiDAR embeddings are those liploc-embed writes for each drive.
    let e = dir.path().join("b.lidar.safetensors");
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-embed"))
        .args(["--modality", "lidar", "-q", "--checkpoint"])
        .arg(&run)
        .arg("--frames")
        .arg(&b)
        .arg("--out")
        .arg(&e)
        .output()
        .unwrap();
    assert!(o.status.success());
    let e = liploc_core::embeddings::Embeddings::read(&e).unwrap();
    assert_eq!(&map.vectors[6 * 256..], &e.vectors[..]);
    // Frames preprocessed otherwise than the run's are refused, nothing written.
    let other = dir.path().join("other.mcap");
    frames_file(&other, 4, 3, false);
    let bad = dir.path().join("bad.map.safetensors");
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-embed"))
        .args(["map", "-q", "--checkpoint"])
        .arg(&run)
        .arg("--frames")
        .arg(&a)
        .arg(&other)
        .arg("--out")
        .arg(&bad)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("other.mcap"));
    assert!(!bad.exists());
}

/// A map built in shards (as a job array does) and merged holds the entries of the map
/// built at once, and says which shards made it.
#[test]
fn a_map_built_in_shards_merges_into_the_whole_map() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    frames_file(&a, 7, 1, true);
    frames_file(&b, 5, 2, true);
    let mut cfg = tiny_config();
    (cfg.batch_size, cfg.epochs) = (4, 1);
    let run = dir.path().join("run");
    untrained_run(&cfg, std::slice::from_ref(&a), &run);
    let map = |out: &std::path::Path, shard: Option<&str>| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_liploc-embed"));
        c.args(["map", "-q", "--batch", "3", "--checkpoint"])
            .arg(&run)
            .arg("--frames")
            .arg(&a)
            .arg(&b)
            .arg("--out")
            .arg(out);
        if let Some(s) = shard {
            c.args(["--shard", s]);
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        liploc_core::map::Map::read(out).unwrap()
    };
    let whole = map(&dir.path().join("whole.map"), None);
    let shards: Vec<_> = (0..3)
        .map(|i| dir.path().join(format!("town.{i}.map")))
        .collect();
    for (i, p) in shards.iter().enumerate() {
        let part = map(p, Some(&format!("{i}/3")));
        assert!(
            part.frames.iter().all(|f| f % 3 == i as i64),
            "{:?}",
            part.frames
        );
    }
    let merged = dir.path().join("merged.map");
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-embed"))
        .arg("merge")
        .arg("--out")
        .arg(&merged)
        .args(shards.iter().rev())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("12 map entries from 3 shards"));
    let merged = liploc_core::map::Map::read(&merged).unwrap();
    assert_eq!(
        (&merged.frames, &merged.drive_of, &merged.drives),
        (&whole.frames, &whole.drive_of, &whole.drives)
    );
    assert_eq!(merged.poses, whole.poses);
    // Batches of 3 over other frames: the same vectors to rounding.
    for (x, y) in merged.vectors.iter().zip(&whole.vectors) {
        assert!((x - y).abs() < 1e-5, "{x} vs {y}");
    }
    // A shard given twice overlaps: refused, nothing written.
    let again = dir.path().join("again.map");
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-embed"))
        .arg("merge")
        .arg("--out")
        .arg(&again)
        .args([&shards[0], &shards[0]])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("appears twice"));
    assert!(!again.exists());
}

/// A missing input: one line naming the flag, then the file with its cause, once.
#[test]
fn a_missing_input_names_its_flag_and_file_once() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing");
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-embed"))
        .arg("--checkpoint")
        .arg(missing.join("run"))
        .arg("--frames")
        .arg(missing.join("f.mcap"))
        .args(["--modality", "camera", "--out"])
        .arg(dir.path().join("e.safetensors"))
        .output()
        .unwrap();
    liploc_cli::assert_error(
        &o,
        "liploc-embed",
        &format!(
            "--frames: {}: No such file or directory (os error 2)",
            missing.join("f.mcap").display()
        ),
    );
}

/// An ensemble of two runs: each frame's embeddings of both, side by side, each scaled by
/// 1/sqrt(2); named by an ensemble hash of its own; runs without normalised embeddings
/// refused.
#[test]
fn an_ensemble_is_its_members_side_by_side() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("f.mcap");
    frames_file(&frames, 6, 5, true);
    let run = |name: &str, seed: u64, normalize: bool| {
        let mut cfg = tiny_config();
        (cfg.batch_size, cfg.epochs, cfg.seed) = (4, 1, seed);
        cfg.model.normalize = normalize;
        let run = dir.path().join(name);
        untrained_run(&cfg, std::slice::from_ref(&frames), &run);
        run
    };
    let (a, b, raw) = (run("a", 1, true), run("b", 2, true), run("raw", 3, false));
    let embed = |runs: &[&std::path::Path], out: &str| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_liploc-embed"));
        c.args(["--modality", "camera", "-q", "--frames"])
            .arg(&frames);
        for r in runs {
            c.arg("--checkpoint").arg(r);
        }
        let out = dir.path().join(out);
        let o = c.arg("--out").arg(&out).output().unwrap();
        (o, out)
    };
    let read = |runs: &[&std::path::Path], out: &str| {
        let (o, path) = embed(runs, out);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        liploc_core::embeddings::Embeddings::read(&path).unwrap()
    };
    let (ea, eb, eab) = (
        read(&[&a], "a.emb"),
        read(&[&b], "b.emb"),
        read(&[&a, &b], "ab.emb"),
    );
    let d = ea.dim;
    assert_eq!(eab.dim, 2 * d);
    let scale = 1.0 / 2f32.sqrt();
    for r in 0..6 {
        let row = &eab.vectors[r * 2 * d..(r + 1) * 2 * d];
        let want: Vec<f32> = ea.vectors[r * d..(r + 1) * d]
            .iter()
            .chain(&eb.vectors[r * d..(r + 1) * d])
            .map(|x| x * scale)
            .collect();
        assert_eq!(row, want.as_slice(), "row {r}");
        let norm: f32 = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "row {r}: norm {norm}");
    }
    assert_ne!(ea.vectors[..d], eb.vectors[..d], "the two runs must differ");
    assert!(eab.checkpoint_hash.starts_with("ensemble:"));
    let eba = read(&[&b, &a], "ba.emb");
    assert_ne!(eab.checkpoint_hash, eba.checkpoint_hash);
    assert_ne!(eab.checkpoint_hash, ea.checkpoint_hash);
    // A member whose embeddings are not normalised would weigh the others by its lengths.
    let (o, out) = embed(&[&a, &raw], "bad.emb");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("an ensemble needs normalised embeddings"),
        "{err}"
    );
    assert!(!out.exists());
}
