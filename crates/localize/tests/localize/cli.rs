//! liploc-localize on small files made here: a frames file with ground truth, the
//! outputs read back independently, and each bad input refused with the file named and
//! nothing written.

use crate::common::{check_mcap, json_messages, layout_topics, topics};
use liploc_core::frames::FramesReader;
use liploc_testkit::{frames_file_at, tiny_config, untrained_run};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

struct Setup {
    _dir: tempfile::TempDir,
    root: PathBuf,
    frames: PathBuf,
    run: PathBuf,
    map: PathBuf,
}

/// 20 places along a bent road (KITTI camera frame: ground x, z), an untrained run on
/// them and its map.
fn setup() -> Setup {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let frames = root.join("drive.mcap");
    let positions: Vec<[f64; 3]> = (0..20)
        .map(|i| {
            let i = i as f64;
            [3.0 * i, 0.0, 8.0 * i - 0.2 * i * i]
        })
        .collect();
    frames_file_at(&frames, &positions, 1, true);
    let run = root.join("run");
    untrained_run(&tiny_config(), std::slice::from_ref(&frames), &run);
    let map = root.join("map.safetensors");
    make_map(&run, &frames, &map);
    Setup {
        _dir: dir,
        root,
        frames,
        run,
        map,
    }
}

fn make_map(run: &Path, frames: &Path, out: &Path) {
    let device = Default::default();
    let ck = liploc_embed::load_checkpoint::<liploc_model::CpuBackend>(
        run,
        "model.safetensors",
        &device,
    )
    .unwrap();
    liploc_embed::map_to_file(
        &ck,
        &[frames.to_path_buf()],
        liploc_embed::MapOptions {
            batch: 8,
            shard: None,
        },
        &device,
        |_| {},
        out,
    )
    .unwrap();
}

fn localize(s: &Setup, map: &Path, query: &[&str], out: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_liploc-localize"))
        .args(["--checkpoint".as_ref(), s.run.as_os_str()])
        .args(["--map".as_ref(), map.as_os_str()])
        .args(query)
        .args(["--out".as_ref(), out.as_os_str(), "-q".as_ref()])
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn a_frames_file_is_localized_with_ground_truth_in_both_outputs() {
    let s = setup();
    let out = s.root.join("loc");
    let frames = s.frames.to_str().unwrap();
    let o = localize(&s, &s.map, &["--frames", frames, "--k", "4"], &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let truth: Vec<_> = FramesReader::open(&s.frames)
        .unwrap()
        .iter()
        .map(|f| f.unwrap().pose.unwrap().translation())
        .collect();
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(out.join("poses.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 20);
    let mut within = 0;
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(
            (l["query"].as_u64(), l["frame"].as_u64()),
            (Some(i as u64), Some(i as u64))
        );
        assert_eq!(l["timestamp_ns"], i as u64 * 100_000_000);
        let c = l["candidates"].as_array().unwrap();
        assert_eq!(c.len(), 4);
        let scores: Vec<f64> = c.iter().map(|c| c["score"].as_f64().unwrap()).collect();
        assert!(scores.windows(2).all(|w| w[0] >= w[1]), "{scores:?}");
        assert_eq!(c[0], l["estimate"]);
        // The error is the ground-plane (x, z) distance from the named map frame's
        // position to the query's own.
        let j = l["estimate"]["frame"].as_u64().unwrap() as usize;
        let (e, g) = (truth[j], truth[i]);
        let want = ((e[0] - g[0]).powi(2) + (e[2] - g[2]).powi(2)).sqrt();
        assert!((l["error_m"].as_f64().unwrap() - want).abs() < 1e-9);
        let gt: Vec<f64> = l["ground_truth"]["position"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(gt, g.to_vec());
        within += (want <= 20.0) as usize;
    }
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("localization.json")).unwrap())
            .unwrap();
    assert_eq!(record["format"], "liploc.localization/1");
    assert_eq!(record["summary"]["queries"], 20);
    assert_eq!(record["summary"]["with_ground_truth"], 20);
    assert_eq!(record["summary"]["within_20m"], within);
    assert_eq!(record["checkpoint_hash"].as_str().unwrap().len(), 64);
    check_mcap(&out.join("localization.mcap"), 20, true);
    // The error topic carries each query's error of poses.jsonl, for a plot panel.
    let errors = json_messages(&out.join("localization.mcap"), "/localization/error");
    for (m, l) in errors.iter().zip(&lines) {
        assert_eq!(m["query"], l["query"]);
        assert_eq!(m["error_m"], l["error_m"]);
        assert_eq!(m["within_20m"], l["error_m"].as_f64().unwrap() <= 20.0);
    }
    // The Foxglove layouts of docs/foxglove read topics (and fields) these files hold.
    let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/foxglove");
    for (layout, file) in [
        ("frames.json", s.frames.clone()),
        ("localization.json", out.join("localization.mcap")),
    ] {
        let text = std::fs::read_to_string(docs.join(layout)).unwrap();
        let read = layout_topics(&serde_json::from_str(&text).unwrap());
        assert!(read.len() >= 3, "{layout}: {read:?}");
        let held = topics(&file);
        for (topic, field) in read {
            assert!(
                held.contains(&topic),
                "{layout} reads {topic}; the file holds {held:?}"
            );
            if let Some(field) = field {
                let messages = json_messages(&file, &topic);
                assert!(!messages.is_empty() && messages.iter().all(|m| m[&field].is_number()));
            }
        }
    }

    // A previous output is replaced whole; a folder of anything else is refused.
    std::fs::write(out.join("stale.txt"), "old").unwrap();
    let o = localize(&s, &s.map, &["--frames", frames], &out);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!out.join("stale.txt").exists());
    let notes = s.root.join("notes");
    std::fs::create_dir(&notes).unwrap();
    std::fs::write(notes.join("keep.txt"), "mine").unwrap();
    let o = localize(&s, &s.map, &["--frames", frames], &notes);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(notes.join("keep.txt").exists());
    let leftovers: Vec<_> = std::fs::read_dir(&s.root)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn bad_inputs_are_refused_naming_the_file_and_nothing_is_written() {
    let s = setup();
    let out = s.root.join("loc");
    let refused = |o: &Output, what: &[&str]| {
        let e = stderr(o);
        assert!(!o.status.success(), "accepted: {e}");
        for w in what {
            assert!(e.contains(w), "{w:?} not in: {e}");
        }
        assert!(!out.exists(), "output written");
    };

    // Images: one of them truncated.
    let images = s.root.join("images");
    std::fs::create_dir(&images).unwrap();
    let img = image::RgbImage::from_fn(64, 32, |x, y| image::Rgb([x as u8 * 4, y as u8 * 8, 90]));
    img.save(images.join("0000.png")).unwrap();
    let bytes = std::fs::read(images.join("0000.png")).unwrap();
    std::fs::write(images.join("0001.png"), &bytes[..bytes.len() / 3]).unwrap();
    let o = localize(&s, &s.map, &["--images", images.to_str().unwrap()], &out);
    refused(&o, &["0001.png", "PNG"]);
    // Without the bad one, the folder localizes (a JPEG beside the PNG).
    std::fs::remove_file(images.join("0001.png")).unwrap();
    image::DynamicImage::ImageRgb8(img)
        .save(images.join("0001.jpg"))
        .unwrap();
    let ok = s.root.join("ok");
    let o = localize(&s, &s.map, &["--images", images.to_str().unwrap()], &ok);
    assert!(o.status.success(), "{}", stderr(&o));
    check_mcap(&ok.join("localization.mcap"), 2, false);

    // A map made by other weights.
    let mut other = tiny_config();
    other.seed = 7;
    let other_run = s.root.join("other-run");
    untrained_run(&other, std::slice::from_ref(&s.frames), &other_run);
    let other_map = s.root.join("other.map.safetensors");
    make_map(&other_run, &s.frames, &other_map);
    let frames = s.frames.to_str().unwrap();
    let o = localize(&s, &other_map, &["--frames", frames], &out);
    refused(&o, &["other.map.safetensors", "other weights"]);

    // An empty map (a map file with no rows).
    let empty = s.root.join("empty.map.safetensors");
    write_empty_map(&empty);
    let o = localize(&s, &empty, &["--frames", frames], &out);
    refused(&o, &["empty.map.safetensors", "empty"]);

    // A frames file made at another camera size than the checkpoint's frames.
    let config = s.run.join("config.json");
    let text = std::fs::read_to_string(&config).unwrap();
    std::fs::write(
        &config,
        text.replace("\"camera_width\": 32", "\"camera_width\": 48"),
    )
    .unwrap();
    let o = localize(&s, &s.map, &["--frames", frames], &out);
    refused(&o, &["drive.mcap", "32x16", "48x16"]);
    // A checkpoint trained on the fisheye pair: single images are refused, and so are
    // perspective frames.
    std::fs::write(
        &config,
        text.replace(
            "\"camera_width\": 32",
            "\"camera\": \"fisheye-release\", \"camera_width\": 32",
        ),
    )
    .unwrap();
    let o = localize(&s, &s.map, &["--images", images.to_str().unwrap()], &out);
    refused(&o, &["fisheye-release", "--frames"]);
    assert_eq!(o.status.code(), Some(2));
    let o = localize(&s, &s.map, &["--frames", frames], &out);
    refused(
        &o,
        &[
            "drive.mcap",
            "perspective camera",
            "--camera fisheye-release",
        ],
    );
    std::fs::write(&config, text).unwrap();

    // Images and frames together, or neither: usage errors.
    let o = localize(&s, &s.map, &["--frames", frames, "--images", "x"], &out);
    assert_eq!(o.status.code(), Some(2));
    let o = localize(&s, &s.map, &[], &out);
    assert_eq!(o.status.code(), Some(2));
    refused(&o, &["--images"]);
}

fn write_empty_map(path: &Path) {
    use liploc_core::tensorfile::{write_tensor_file, TensorData};
    let meta = [
        ("drives", "[]"),
        ("checkpoint_hash", "x"),
        ("model", "{}"),
        ("normalized", "true"),
        ("ground_axes", "0,2"),
        ("provenance", "{}"),
    ]
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .into_iter()
    .collect();
    write_tensor_file(
        path,
        liploc_core::map::MAP_FORMAT,
        vec![
            ("embeddings", vec![0, 4], TensorData::F32(&[])),
            ("frame", vec![0], TensorData::I64(&[])),
            ("drive", vec![0], TensorData::I64(&[])),
            ("pose", vec![0, 7], TensorData::F64(&[])),
        ],
        meta,
    )
    .unwrap();
}

/// A missing input: one line naming the flag, then the file with its cause, once.
#[test]
fn a_missing_input_names_its_flag_and_file_once() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing");
    let o = Command::new(env!("CARGO_BIN_EXE_liploc-localize"))
        .arg("--checkpoint")
        .arg(missing.join("run"))
        .arg("--map")
        .arg(missing.join("map.safetensors"))
        .arg("--images")
        .arg(dir.path())
        .arg("--out")
        .arg(dir.path().join("out"))
        .output()
        .unwrap();
    liploc_cli::assert_error(
        &o,
        "liploc-localize",
        &format!(
            "--map: {}: No such file or directory (os error 2)",
            missing.join("map.safetensors").display()
        ),
    );
}

/// `--index ivf` with every cell probed places each query as the exact search does; its
/// index is saved beside the map on the first run and read back on the next.
#[test]
fn the_ivf_index_places_as_exact_search_and_is_saved_beside_the_map() {
    let s = setup();
    let frames = s.frames.to_str().unwrap();
    let exact = s.root.join("exact");
    let o = localize(&s, &s.map, &["--frames", frames, "--k", "3"], &exact);
    assert!(o.status.success(), "{}", stderr(&o));
    let ivf_args = [
        "--frames", frames, "--k", "3", "--index", "ivf", "--nlist", "4", "--nprobe", "4",
    ];
    let saved = s.root.join("map.safetensors.ivf");
    let approx = s.root.join("approx");
    let o = localize(&s, &s.map, &ivf_args, &approx);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(saved.exists(), "the index is saved beside the map");
    let built = std::fs::metadata(&saved).unwrap().modified().unwrap();
    let frames_of = |dir: &Path| -> Vec<Vec<(u64, f64)>> {
        std::fs::read_to_string(dir.join("poses.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                v["candidates"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|c| (c["frame"].as_u64().unwrap(), c["score"].as_f64().unwrap()))
                    .collect()
            })
            .collect()
    };
    let (want, got) = (frames_of(&exact), frames_of(&approx));
    assert_eq!(want.len(), 20);
    for (w, g) in want.iter().zip(&got) {
        assert_eq!(
            w.iter().map(|c| c.0).collect::<Vec<_>>(),
            g.iter().map(|c| c.0).collect::<Vec<_>>()
        );
        for (a, b) in w.iter().zip(g) {
            assert!((a.1 - b.1).abs() < 1e-5, "{a:?} vs {b:?}");
        }
    }
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(approx.join("localization.json")).unwrap())
            .unwrap();
    assert_eq!(record["provenance"]["parameters"]["index"], "ivf");
    assert!(record["timing_s"]["open"].as_f64().unwrap() > 0.0);
    // The second run reads it (the file is not rewritten).
    let again = s.root.join("again");
    let o = localize(&s, &s.map, &ivf_args, &again);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        std::fs::metadata(&saved).unwrap().modified().unwrap(),
        built
    );
    assert_eq!(frames_of(&again), got);
    // Sequences need the exact index.
    let o = localize(
        &s,
        &s.map,
        &[
            "--frames",
            frames,
            "--index",
            "ivf",
            "--sequence-length",
            "3",
        ],
        &s.root.join("seq"),
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--index exact"));
}
