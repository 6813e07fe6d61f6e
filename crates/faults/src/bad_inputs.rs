//! The catalogue of bad inputs: each case breaks one file (or argument) and runs the stage
//! that reads it. A clean answer is the expected exit code, a message on stderr that names
//! the file (and frame, where there is one), and nothing at the output path.

use crate::pipeline::{args as os, Pipeline, TINY_TRAINING};
use anyhow::{Context, Result};
use liploc_core::frames::{FramesMeta, FramesReader, FramesWriter};
use std::collections::HashMap;
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::Command;

/// What one case expects and what it got.
#[derive(Debug, Clone)]
pub struct CaseOutcome {
    pub name: String,
    pub stage: String,
    pub expected_code: i32,
    pub code: Option<i32>,
    pub message: String,
    pub clean: bool,
    pub problems: Vec<String>,
}

struct Case {
    name: String,
    stage: &'static str,
    program: PathBuf,
    args: Vec<OsString>,
    code: i32,
    /// Each must appear in stderr (file names, frame numbers, the remedy).
    needles: Vec<String>,
    output: PathBuf,
}

fn copy_tree(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to)?;
    for e in std::fs::read_dir(from)? {
        let e = e?;
        let target = to.join(e.file_name());
        if e.path().is_dir() {
            copy_tree(&e.path(), &target)?;
        } else {
            std::fs::copy(e.path(), &target)?;
        }
    }
    Ok(())
}

const DRIVE: &str = "2013_05_28_drive_0000_sync";

/// Rewrite a safetensors file tensor by tensor (`edit` returns the new dtype, shape and
/// bytes, or `None` to drop the tensor), keeping the header metadata.
fn rewrite_safetensors(
    from: &Path,
    to: &Path,
    edit: impl Fn(
        &str,
        safetensors::Dtype,
        &[usize],
        &[u8],
    ) -> Option<(safetensors::Dtype, Vec<usize>, Vec<u8>)>,
) -> Result<()> {
    let bytes = std::fs::read(from)?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)?;
    let st = safetensors::SafeTensors::deserialize(&bytes)?;
    let mut owned = Vec::new();
    for (name, view) in st.tensors() {
        if let Some((dtype, shape, data)) = edit(&name, view.dtype(), view.shape(), view.data()) {
            owned.push((name, dtype, shape, data));
        }
    }
    let views: Vec<(String, safetensors::tensor::TensorView)> = owned
        .iter()
        .map(|(n, d, s, b)| {
            Ok((
                n.clone(),
                safetensors::tensor::TensorView::new(*d, s.clone(), b)?,
            ))
        })
        .collect::<Result<_>>()?;
    let metadata: Option<HashMap<String, String>> = meta.metadata().clone();
    std::fs::write(to, safetensors::serialize(views, metadata)?)?;
    Ok(())
}

fn f64_bytes(v: impl Iterator<Item = f64>) -> Vec<u8> {
    v.flat_map(|x| x.to_le_bytes()).collect()
}

/// Build every case's broken inputs under `dir` (tiny worlds, copies of the pipeline's files).
fn cases(p: &Pipeline, dir: &Path) -> Result<Vec<Case>> {
    let synth = p.exe("liploc-synth");
    let pre = p.exe("liploc-preprocess");
    let train = p.exe("liploc-train");
    let embed = p.exe("liploc-embed");
    let retrieve = p.exe("liploc-retrieve");
    let evaluate = p.exe("liploc-evaluate");
    let export = p.exe("liploc-export");
    // Tiny worlds in both layouts, made once.
    let w360 = dir.join("world360");
    let wk = dir.join("worldkitti");
    for (root, layout, seq) in [(&w360, "kitti360", "0"), (&wk, "kitti", "00")] {
        if !root.join("synth.json").exists() {
            // The KITTI-360 world has its two fisheye cameras too (small: 140 x 140).
            let fisheye: &[&str] = if layout == "kitti360" {
                &["--fisheye", "--fisheye-scale", "0.1"]
            } else {
                &[]
            };
            let o = Command::new(&synth)
                .args(["--layout", layout, "--sequences", seq, "--frame-count", "4"])
                .args(fisheye)
                .args([
                    "--image-scale",
                    "0.2",
                    "--azimuth-steps",
                    "600",
                    "--blocks",
                    "3",
                    "-q",
                ])
                .arg("--out")
                .arg(root)
                .output()?;
            anyhow::ensure!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        }
    }
    let mut cases = Vec::new();
    let n = std::cell::Cell::new(0);
    let case_dir = || {
        n.set(n.get() + 1);
        let d = dir.join(format!("case-{:02}", n.get()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).map(|_| d)
    };

    // ---- preprocess: a KITTI-360 world broken one file at a time ----
    let scan = |root: &Path, i: u32| {
        root.join(format!(
            "data_3d_raw/{DRIVE}/velodyne_points/data/{i:010}.bin"
        ))
    };
    let image = |root: &Path, i: u32| {
        root.join(format!(
            "data_2d_raw/{DRIVE}/image_00/data_rect/{i:010}.png"
        ))
    };
    let preprocess_case = |name: &str,
                           code: i32,
                           needles: &[&str],
                           extra: &[&str],
                           breaker: &dyn Fn(&Path) -> Result<()>|
     -> Result<Case> {
        let d = case_dir()?;
        let root = d.join("world");
        copy_tree(&w360, &root)?;
        breaker(&root)?;
        let out = d.join("out.mcap");
        let mut args = os(&[&"--dataset", &"kitti360", &"--root", &root, &"--out", &out]);
        if !extra.contains(&"--sequence") {
            args.extend(os(&[&"--sequence", &"0"]));
        }
        args.extend(extra.iter().map(OsString::from));
        Ok(Case {
            name: name.into(),
            stage: "preprocess",
            program: pre.clone(),
            args,
            code,
            needles: needles.iter().map(|s| s.to_string()).collect(),
            output: out,
        })
    };
    let truncate = |p: PathBuf, keep: usize| -> Result<()> {
        let b = std::fs::read(&p)?;
        std::fs::write(&p, &b[..keep.min(b.len())])?;
        Ok(())
    };
    cases.push(preprocess_case(
        "truncated scan (5 bytes short)",
        1,
        &["0000000001.bin", "frame 1", "multiple of 16"],
        &[],
        &|r| {
            let p = scan(r, 1);
            let len = std::fs::metadata(&p)?.len() as usize;
            truncate(p, len - 5)
        },
    )?);
    cases.push(preprocess_case(
        "odd-length scan (17 bytes)",
        1,
        &["0000000002.bin", "frame 2"],
        &[],
        &|r| truncate(scan(r, 2), 17),
    )?);
    cases.push(preprocess_case(
        "empty scan (0 bytes)",
        1,
        &["0000000001.bin", "empty"],
        &[],
        &|r| truncate(scan(r, 1), 0),
    )?);
    cases.push(preprocess_case(
        "NaN and infinite coordinates: dropped and counted",
        0,
        &["3 non-finite dropped"],
        &[],
        &|r| {
            let p = scan(r, 0);
            let mut b = std::fs::read(&p)?;
            for (k, v) in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY]
                .iter()
                .enumerate()
            {
                let at = 16 * (10 + 100 * k);
                b[at..at + 4].copy_from_slice(&v.to_le_bytes());
            }
            Ok(std::fs::write(&p, b)?)
        },
    )?);
    cases.push(preprocess_case(
        "huge coordinates (1e30 m): beyond the 50 m cap",
        0,
        &["wrote"],
        &[],
        &|r| {
            let p = scan(r, 3);
            let mut b = std::fs::read(&p)?;
            for k in 0..50 {
                let at = 16 * (7 + 31 * k);
                b[at..at + 4].copy_from_slice(&1e30f32.to_le_bytes());
            }
            Ok(std::fs::write(&p, b)?)
        },
    )?);
    // ---- preprocess: the fisheye pair (KITTI-360's image_02 / image_03) ----
    let fisheye_image = |root: &Path, camera: &str, i: u32| {
        root.join(format!("data_2d_raw/{DRIVE}/{camera}/data_rgb/{i:010}.png"))
    };
    let release = ["--camera", "fisheye-release"];
    let calibrated = ["--camera", "fisheye-calibrated"];
    cases.push(preprocess_case(
        "fisheye: corrupt image_03 PNG",
        1,
        &["image_03/data_rgb/0000000002.png", "frame 2", "PNG"],
        &release,
        &|r| {
            let p = fisheye_image(r, "image_03", 2);
            let len = std::fs::metadata(&p)?.len() as usize;
            truncate(p, len / 2)
        },
    )?);
    cases.push(preprocess_case(
        "fisheye: missing image_02 image: dropped and counted",
        0,
        &["1 frames dropped for a missing fisheye image (1: image_02)"],
        &release,
        &|r| Ok(std::fs::remove_file(fisheye_image(r, "image_02", 1))?),
    )?);
    cases.push(preprocess_case(
        "fisheye: missing image_02 image, --strict",
        1,
        &["0000000001.bin", "no image_02 fisheye image", "--strict"],
        &["--camera", "fisheye-release", "--strict"],
        &|r| Ok(std::fs::remove_file(fisheye_image(r, "image_02", 1))?),
    )?);
    cases.push(preprocess_case(
        "fisheye-calibrated: no calibration/image_02.yaml",
        1,
        &["calibration/image_02.yaml", "fisheye-release needs none"],
        &calibrated,
        &|r| Ok(std::fs::remove_file(r.join("calibration/image_02.yaml"))?),
    )?);
    cases.push(preprocess_case(
        "fisheye-calibrated: a word for a number in image_03.yaml",
        1,
        &[
            "image_03.yaml",
            "distortion_parameters.k2",
            "not a finite number",
        ],
        &calibrated,
        &|r| {
            let p = r.join("calibration/image_03.yaml");
            let text = std::fs::read_to_string(&p)?;
            let bad: String = text
                .lines()
                .map(|l| {
                    if l.trim_start().starts_with("k2:") {
                        "   k2: unknown"
                    } else {
                        l
                    }
                })
                .collect::<Vec<_>>()
                .join("\n");
            Ok(std::fs::write(&p, bad)?)
        },
    )?);
    cases.push(preprocess_case(
        "fisheye-calibrated: image_02.yaml of another camera model",
        1,
        &["image_02.yaml", "only the MEI"],
        &calibrated,
        &|r| {
            let p = r.join("calibration/image_02.yaml");
            let text = std::fs::read_to_string(&p)?;
            Ok(std::fs::write(
                &p,
                text.replace("model_type: MEI", "model_type: PINHOLE"),
            )?)
        },
    )?);
    cases.push(preprocess_case(
        "missing camera image, --strict",
        1,
        &["0000000002.bin", "no camera image", "--strict"],
        &["--strict"],
        &|r| Ok(std::fs::remove_file(image(r, 2))?),
    )?);
    cases.push(preprocess_case(
        "zero-byte PNG",
        1,
        &["0000000001.png", "frame 1", "PNG"],
        &[],
        &|r| truncate(image(r, 1), 0),
    )?);
    cases.push(preprocess_case(
        "truncated PNG",
        1,
        &["0000000002.png", "frame 2", "PNG"],
        &[],
        &|r| {
            let p = image(r, 2);
            let len = std::fs::metadata(&p)?.len() as usize;
            truncate(p, len / 3)
        },
    )?);
    cases.push(preprocess_case(
        "PNG of another size",
        1,
        &["0000000003.png", "frame 3", "first"],
        &[],
        &|r| {
            let img = image_rs_rgb(40, 30);
            Ok(std::fs::write(image(r, 3), img)?)
        },
    )?);
    cases.push(preprocess_case(
        "16-bit PNG",
        1,
        &["0000000002.png", "8 bits"],
        &[],
        &|r| Ok(std::fs::write(image(r, 2), png16(40, 30))?),
    )?);
    cases.push(preprocess_case(
        "non-numeric calibration",
        1,
        &["perspective.txt", "not a number"],
        &[],
        &|r| {
            let p = r.join("calibration/perspective.txt");
            let t = std::fs::read_to_string(&p)?;
            Ok(std::fs::write(
                &p,
                t.replacen("P_rect_00: ", "P_rect_00: x", 1),
            )?)
        },
    )?);
    cases.push(preprocess_case(
        "non-numeric pose",
        1,
        &["poses.txt"],
        &[],
        &|r| {
            let p = r.join(format!("data_poses/{DRIVE}/poses.txt"));
            let t = std::fs::read_to_string(&p)?;
            let mut lines: Vec<String> = t.lines().map(str::to_string).collect();
            lines[1] = lines[1].replacen(' ', " nope ", 2);
            Ok(std::fs::write(&p, lines.join("\n") + "\n")?)
        },
    )?);
    cases.push(preprocess_case(
        "no data_3d_raw folder",
        1,
        &["data_3d_raw", "kitti360"],
        &[],
        &|r| Ok(std::fs::remove_dir_all(r.join("data_3d_raw"))?),
    )?);
    cases.push(preprocess_case(
        "unknown sequence",
        1,
        &["unknown sequence", "found:"],
        &["--sequence", "7"],
        &|_| Ok(()),
    )?);
    cases.push(preprocess_case(
        "--camera-size 0x10",
        2,
        &["--camera-size"],
        &["--camera-size", "0x10"],
        &|_| Ok(()),
    )?);
    cases.push(preprocess_case(
        "--shard 3/2",
        2,
        &["--shard"],
        &["--shard", "3/2"],
        &|_| Ok(()),
    )?);
    // KITTI odometry: pose rows and times lines must match the frames.
    for (name, file, needle) in [
        (
            "missing pose line (KITTI odometry)",
            "poses/00.txt",
            "pose rows",
        ),
        (
            "times.txt one line short",
            "sequences/00/times.txt",
            "lines",
        ),
    ] {
        let d = case_dir()?;
        let root = d.join("world");
        copy_tree(&wk, &root)?;
        let p = root.join(file);
        let t = std::fs::read_to_string(&p)?;
        let lines: Vec<&str> = t.lines().collect();
        std::fs::write(&p, lines[..lines.len() - 1].join("\n") + "\n")?;
        let out = d.join("out.mcap");
        cases.push(Case {
            name: name.into(),
            stage: "preprocess",
            program: pre.clone(),
            args: os(&[
                &"--dataset",
                &"kitti",
                &"--root",
                &root,
                &"--sequence",
                &"00",
                &"--out",
                &out,
            ]),
            code: 1,
            needles: vec![file.rsplit('/').next().unwrap().into(), needle.into()],
            output: out,
        });
    }

    // ---- train: broken frames files and arguments ----
    let f0 = p.path("f0.mcap");
    let train_args = |frames: &Path, out: &Path| {
        let mut a = os(&[&"--frames", &frames, &"--out", &out, &"--epochs", &"1"]);
        a.extend(TINY_TRAINING.iter().map(OsString::from));
        a
    };
    let train_case = |name: &str,
                      code: i32,
                      needles: Vec<String>,
                      make: &dyn Fn(&Path) -> Result<PathBuf>,
                      extra: &[&str]|
     -> Result<Case> {
        let d = case_dir()?;
        let frames = make(&d)?;
        let out = d.join("run");
        let mut args = train_args(&frames, &out);
        args.extend(extra.iter().map(OsString::from));
        Ok(Case {
            name: name.into(),
            stage: "train",
            program: train.clone(),
            args,
            code,
            needles,
            output: out,
        })
    };
    cases.push(train_case(
        "bit-flipped frames MCAP",
        1,
        vec!["bad.mcap".into()],
        &|d| {
            let mut b = std::fs::read(&f0)?;
            let at = b.len() / 2;
            b[at] ^= 0x55;
            let p = d.join("bad.mcap");
            std::fs::write(&p, b)?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(train_case(
        "truncated frames MCAP",
        1,
        vec!["bad.mcap".into()],
        &|d| {
            let b = std::fs::read(&f0)?;
            let p = d.join("bad.mcap");
            std::fs::write(&p, &b[..b.len() * 2 / 3])?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(train_case(
        "frames MCAP of format version 2",
        1,
        vec!["v2.mcap".into(), "liploc.frames/2".into(), "newer".into()],
        &|d| {
            let p = d.join("v2.mcap");
            let r = FramesReader::open(&f0)?;
            let mut w = FramesWriter::create_with_version(&p, 2)?;
            for f in r.iter() {
                w.write_frame(&f?)?;
            }
            w.finish(r.meta().clone())?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(train_case(
        "empty frames file",
        1,
        vec!["empty.mcap".into(), "at least 2".into()],
        &|d| {
            let p = d.join("empty.mcap");
            let meta: FramesMeta = FramesReader::open(&f0)?.meta().clone();
            FramesWriter::create(&p)?.finish(meta)?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(train_case(
        "--val-fraction 1.5",
        2,
        vec!["--val-fraction".into()],
        &|_| Ok(f0.clone()),
        &["--val-fraction", "1.5"],
    )?);
    cases.push(train_case(
        "--temperature 0",
        2,
        vec!["--temperature".into()],
        &|_| Ok(f0.clone()),
        &["--temperature", "0"],
    )?);
    {
        let d = case_dir()?;
        let list = d.join("list.json");
        std::fs::write(&list, "[\"f0.mcap\",")?;
        let out = d.join("run");
        cases.push(Case {
            name: "--frames-list that is not JSON".into(),
            stage: "train",
            program: train.clone(),
            args: os(&[&"--frames-list", &list, &"--out", &out, &"-q"]),
            code: 1,
            needles: vec!["list.json".into()],
            output: out,
        });
        let notes = d.join("notes");
        std::fs::create_dir_all(&notes)?;
        std::fs::write(notes.join("todo.txt"), "keep")?;
        cases.push(Case {
            name: "--resume of a folder that is not a run".into(),
            stage: "train",
            program: train.clone(),
            args: os(&[&"--resume", &notes, &"-q"]),
            code: 1,
            needles: vec!["config.json".into()],
            output: notes.join("config.json"),
        });
    }

    // ---- embed: broken checkpoints and frames ----
    let run = p.path("run");
    let embed_case = |name: &str,
                      code: i32,
                      needles: Vec<String>,
                      breaker: &dyn Fn(&Path) -> Result<()>,
                      frames: Option<PathBuf>|
     -> Result<Case> {
        let d = case_dir()?;
        let ck = d.join("run");
        copy_tree(&run, &ck)?;
        breaker(&ck)?;
        let out = d.join("e.safetensors");
        let frames = frames.unwrap_or_else(|| p.path("f1.mcap"));
        Ok(Case {
            name: name.into(),
            stage: "embed",
            program: embed.clone(),
            args: os(&[
                &"--checkpoint",
                &ck,
                &"--frames",
                &frames,
                &"--modality",
                &"lidar",
                &"--out",
                &out,
                &"-q",
            ]),
            code,
            needles,
            output: out,
        })
    };
    let edit_config = |ck: &Path, f: &dyn Fn(&mut serde_json::Value)| -> Result<()> {
        let p = ck.join("config.json");
        let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p)?)?;
        f(&mut v);
        Ok(std::fs::write(&p, serde_json::to_vec_pretty(&v)?)?)
    };
    cases.push(embed_case(
        "checkpoint whose config does not match its weights",
        1,
        vec!["model.safetensors".into(), "does not fit".into()],
        &|ck| edit_config(ck, &|v| v["train"]["model"]["projection_dim"] = 64.into()),
        None,
    )?);
    cases.push(embed_case(
        "checkpoint config.json that is not JSON",
        1,
        vec!["config.json".into(), "not JSON".into()],
        &|ck| Ok(std::fs::write(ck.join("config.json"), "{\"format\":")?),
        None,
    )?);
    cases.push(embed_case(
        "checkpoint of format version 2",
        1,
        vec!["config.json".into(), "newer".into()],
        &|ck| edit_config(ck, &|v| v["format"] = "liploc.checkpoint/2".into()),
        None,
    )?);
    cases.push(embed_case(
        "truncated weights",
        1,
        vec!["model.safetensors".into()],
        &|ck| {
            let p = ck.join("model.safetensors");
            let b = std::fs::read(&p)?;
            Ok(std::fs::write(&p, &b[..b.len() / 2])?)
        },
        None,
    )?);
    {
        // Frames preprocessed at another camera size than the run's.
        let d = case_dir()?;
        let other = d.join("other.mcap");
        let o = Command::new(&pre)
            .args([
                "--dataset",
                "kitti360",
                "--sequence",
                "0",
                "--camera-size",
                "48x24",
                "-q",
            ])
            .arg("--root")
            .arg(&w360)
            .arg("--out")
            .arg(&other)
            .output()?;
        anyhow::ensure!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        cases.push(embed_case(
            "frames preprocessed differently from the run's",
            2,
            vec!["other.mcap".into(), "--allow-mismatch".into()],
            &|_| Ok(()),
            Some(other),
        )?);
    }
    cases.push(embed_case(
        "missing frames file",
        1,
        vec!["missing.mcap".into()],
        &|_| Ok(()),
        Some(dir.join("missing.mcap")),
    )?);

    // ---- retrieve: broken embeddings ----
    let (qe, de) = (p.path("q.emb.safetensors"), p.path("d.emb.safetensors"));
    let retrieve_case = |name: &str,
                         code: i32,
                         needles: Vec<String>,
                         make_db: &dyn Fn(&Path) -> Result<PathBuf>,
                         extra: &[&str]|
     -> Result<Case> {
        let d = case_dir()?;
        let db = make_db(&d)?;
        let out = d.join("t.topk.safetensors");
        let mut args = os(&[&"--query", &qe, &"--database", &db, &"--out", &out, &"-q"]);
        args.extend(extra.iter().map(OsString::from));
        Ok(Case {
            name: name.into(),
            stage: "retrieve",
            program: retrieve.clone(),
            args,
            code,
            needles,
            output: out,
        })
    };
    use safetensors::Dtype;
    cases.push(retrieve_case(
        "embeddings of the wrong dtype (f64)",
        1,
        vec!["db.safetensors".into()],
        &|d| {
            let p = d.join("db.safetensors");
            rewrite_safetensors(&de, &p, |n, dt, s, b| {
                if n == "embeddings" {
                    let v = b
                        .chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64);
                    Some((Dtype::F64, s.to_vec(), f64_bytes(v)))
                } else {
                    Some((dt, s.to_vec(), b.to_vec()))
                }
            })?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(retrieve_case(
        "embeddings with a frame tensor of the wrong shape",
        1,
        vec!["db.safetensors".into(), "shape".into()],
        &|d| {
            let p = d.join("db.safetensors");
            rewrite_safetensors(&de, &p, |n, dt, s, b| {
                if n == "frame" {
                    Some((dt, vec![s[0] - 1], b[..b.len() - 8].to_vec()))
                } else {
                    Some((dt, s.to_vec(), b.to_vec()))
                }
            })?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(retrieve_case(
        "embeddings without the position tensor",
        1,
        vec!["db.safetensors".into(), "position".into()],
        &|d| {
            let p = d.join("db.safetensors");
            rewrite_safetensors(&de, &p, |n, dt, s, b| {
                (n != "position").then(|| (dt, s.to_vec(), b.to_vec()))
            })?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(retrieve_case(
        "query and database of different dimension",
        1,
        vec!["db.safetensors".into(), "-d embeddings".into()],
        &|d| {
            let p = d.join("db.safetensors");
            rewrite_safetensors(&de, &p, |n, dt, s, b| {
                if n == "embeddings" {
                    let half = s[1] / 2;
                    let rows: Vec<u8> = b
                        .chunks_exact(s[1] * 4)
                        .flat_map(|r| r[..half * 4].to_vec())
                        .collect();
                    Some((dt, vec![s[0], half], rows))
                } else {
                    Some((dt, s.to_vec(), b.to_vec()))
                }
            })?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(retrieve_case(
        "NaN in a database embedding",
        1,
        vec!["db.safetensors".into(), "frame".into(), "NaN".into()],
        &|d| {
            let p = d.join("db.safetensors");
            rewrite_safetensors(&de, &p, |n, dt, s, b| {
                let mut b = b.to_vec();
                if n == "embeddings" {
                    b[4 * s[1] * 3..4 * s[1] * 3 + 4].copy_from_slice(&f32::NAN.to_le_bytes());
                }
                Some((dt, s.to_vec(), b))
            })?;
            Ok(p)
        },
        &[],
    )?);
    cases.push(retrieve_case(
        "--k 0",
        2,
        vec!["--k".into()],
        &|_| Ok(de.clone()),
        &["--k", "0"],
    )?);
    cases.push(retrieve_case(
        "a top-K file given as embeddings",
        1,
        vec!["t.topk.safetensors".into(), "liploc.embeddings".into()],
        &|_| Ok(p.path("t.topk.safetensors")),
        &[],
    )?);

    // ---- evaluate ----
    let topk = p.path("t.topk.safetensors");
    let evaluate_case = |name: &str,
                         code: i32,
                         needles: Vec<String>,
                         topk: PathBuf,
                         query: PathBuf,
                         database: PathBuf,
                         out: Option<PathBuf>|
     -> Result<Case> {
        let d = case_dir()?;
        let out = out.unwrap_or_else(|| d.join("report"));
        Ok(Case {
            name: name.into(),
            stage: "evaluate",
            program: evaluate.clone(),
            args: os(&[
                &"--topk",
                &topk,
                &"--query",
                &query,
                &"--database",
                &database,
                &"--out",
                &out,
                &"-q",
            ]),
            code,
            needles,
            output: out.join("report.json"),
        })
    };
    cases.push(evaluate_case(
        "top-K of other embeddings",
        1,
        vec!["not computed from".into()],
        topk.clone(),
        de.clone(),
        qe.clone(),
        None,
    )?);
    {
        let d = dir.join("k0");
        std::fs::create_dir_all(&d)?;
        let k0 = d.join("k0.topk.safetensors");
        rewrite_safetensors(&topk, &k0, |_, dt, s, _| Some((dt, vec![s[0], 0], vec![])))?;
        cases.push(evaluate_case(
            "top-K with k = 0",
            1,
            vec!["k0.topk.safetensors".into(), "k = 0".into()],
            k0,
            qe.clone(),
            de.clone(),
            None,
        )?);
        let notes = d.join("reports");
        std::fs::create_dir_all(&notes)?;
        std::fs::write(notes.join("notes.txt"), "keep")?;
        cases.push(evaluate_case(
            "--out a folder of notes",
            2,
            vec!["reports".into(), "not a liploc report".into()],
            topk.clone(),
            qe.clone(),
            de.clone(),
            Some(notes),
        )?);
        let table_out = d.join("table.md");
        cases.push(Case {
            name: "table of a file that is not a report".into(),
            stage: "evaluate",
            program: evaluate.clone(),
            args: os(&[&"table", &qe, &"--out", &table_out]),
            code: 1,
            needles: vec!["q.emb.safetensors".into(), "liploc report".into()],
            output: table_out,
        });
    }

    // ---- export ----
    {
        let d = case_dir()?;
        let out = d.join("best.bin");
        cases.push(Case {
            name: "export to an unknown extension".into(),
            stage: "export",
            program: export.clone(),
            args: os(&[&run, &"--out", &out]),
            code: 2,
            needles: vec!["best.bin".into(), ".pth".into()],
            output: out,
        });
        let out = d.join("best.pth");
        let missing = d.join("no-run");
        cases.push(Case {
            name: "export of a missing run".into(),
            stage: "export",
            program: export.clone(),
            args: os(&[&missing, &"--out", &out]),
            code: 1,
            needles: vec!["no-run".into()],
            output: out,
        });
    }
    // ---- embed map, localize ----
    {
        let (embed, localize) = (p.exe("liploc-embed"), p.exe("liploc-localize"));
        let (run, queries) = (p.path("run"), p.path("f1.mcap"));
        let d = case_dir()?;
        let map = d.join("town.map.safetensors");
        let missing = d.join("missing.mcap");
        cases.push(Case {
            name: "map of a missing frames file".into(),
            stage: "embed-map",
            program: embed.clone(),
            args: os(&[
                &"map",
                &"--checkpoint",
                &run,
                &"--frames",
                &missing,
                &"--out",
                &map,
            ]),
            code: 1,
            needles: vec!["missing.mcap".into()],
            output: map,
        });
        let loc = d.join("loc");
        let localize_in = |name: &str, map: &Path, extra: &[&str], code, needles: Vec<String>| {
            let mut args = os(&[&"--checkpoint", &run, &"--map", &map, &"--frames", &queries]);
            args.extend(os(&[&"--out", &loc]));
            args.extend(extra.iter().map(OsString::from));
            Case {
                name: name.into(),
                stage: "localize",
                program: localize.clone(),
                args,
                code,
                needles,
                output: loc.clone(),
            }
        };
        let no_map = d.join("no.map.safetensors");
        cases.push(localize_in(
            "localize in a missing map",
            &no_map,
            &[],
            1,
            vec!["no.map.safetensors".into()],
        ));
        cases.push(localize_in(
            "localize in embeddings given as the map",
            &p.path("d.emb.safetensors"),
            &[],
            1,
            vec!["d.emb.safetensors".into(), "liploc.map".into()],
        ));
        cases.push(localize_in(
            "localize with --k 0",
            &p.path("town.map.safetensors"),
            &["--k", "0"],
            2,
            vec!["--k".into()],
        ));
    }
    Ok(cases)
}

/// A small 8-bit RGB PNG.
fn image_rs_rgb(w: u32, h: u32) -> Vec<u8> {
    png_bytes(w, h, 8)
}

/// A small 16-bit RGB PNG.
fn png16(w: u32, h: u32) -> Vec<u8> {
    png_bytes(w, h, 16)
}

fn png_bytes(w: u32, h: u32, depth: u8) -> Vec<u8> {
    // PNG by hand (stored zlib blocks): signature, IHDR, IDAT, IEND.
    fn crc(data: &[u8]) -> u32 {
        let mut c = 0xffff_ffffu32;
        for &b in data {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xedb8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }
    fn chunk(out: &mut Vec<u8>, kind: &[u8], data: &[u8]) {
        out.extend((data.len() as u32).to_be_bytes());
        let mut body = kind.to_vec();
        body.extend(data);
        out.extend(&body);
        out.extend(crc(&body).to_be_bytes());
    }
    let bpp = 3 * (depth as usize / 8);
    let mut raw = Vec::new();
    for y in 0..h {
        raw.push(0u8);
        for x in 0..(w as usize * bpp) {
            raw.push(((x + y as usize * 7) % 251) as u8);
        }
    }
    let mut z = vec![0x78, 0x01];
    for (i, block) in raw.chunks(65535).enumerate() {
        let last = (i + 1) * 65535 >= raw.len();
        z.push(u8::from(last));
        z.extend((block.len() as u16).to_le_bytes());
        z.extend((!(block.len() as u16)).to_le_bytes());
        z.extend(block);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for &x in &raw {
        a = (a + x as u32) % 65521;
        b = (b + a) % 65521;
    }
    z.extend(((b << 16) | a).to_be_bytes());
    let mut out = vec![0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];
    let mut ihdr = Vec::new();
    ihdr.extend(w.to_be_bytes());
    ihdr.extend(h.to_be_bytes());
    ihdr.extend([depth, 2, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(&mut out, b"IDAT", &z);
    chunk(&mut out, b"IEND", &[]);
    out
}

/// Run every case.
pub fn run_all(p: &Pipeline, dir: &Path) -> Result<Vec<CaseOutcome>> {
    std::fs::create_dir_all(dir)?;
    let mut out = Vec::new();
    for c in cases(p, dir).context("making the bad inputs")? {
        let o = Command::new(&c.program).args(&c.args).output()?;
        let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
        let mut problems = Vec::new();
        if o.status.code() != Some(c.code) {
            problems.push(format!("exit {:?}, expected {}", o.status.code(), c.code));
        }
        for n in &c.needles {
            if !stderr.contains(n.as_str()) {
                problems.push(format!("message lacks '{n}'"));
            }
        }
        if c.code != 0 && c.output.exists() {
            problems.push(format!("{} was written", c.output.display()));
        }
        if stderr.contains("panicked") || stderr.contains("RUST_BACKTRACE") {
            problems.push("panicked".into());
        }
        out.push(CaseOutcome {
            name: c.name,
            stage: c.stage.into(),
            expected_code: c.code,
            code: o.status.code(),
            message: stderr
                .lines()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("")
                .to_string(),
            clean: problems.is_empty(),
            problems,
        });
    }
    Ok(out)
}
