//! Bad inputs of `liploc-preprocess`: KITTI-360 and KITTI worlds broken one file at a time (scans, PNGs, calibration, poses, the fisheye pair), and bad arguments.

use super::fixtures::{copy_tree, png_rgb16, png_rgb8, truncate, DRIVE};
use super::{Case, Ctx};
use crate::pipeline::args as os;
use anyhow::Result;
use std::ffi::OsString;
use std::path::Path;

pub(super) fn cases(cx: &Ctx) -> Result<Vec<Case>> {
    let pre = cx.p.exe("liploc-preprocess");
    let (w360, wk) = (&cx.w360, &cx.wk);
    let case_dir = || cx.case_dir();
    let mut cases = Vec::new();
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
        copy_tree(w360, &root)?;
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
            let img = png_rgb8(40, 30);
            Ok(std::fs::write(image(r, 3), img)?)
        },
    )?);
    cases.push(preprocess_case(
        "16-bit PNG",
        1,
        &["0000000002.png", "8 bits"],
        &[],
        &|r| Ok(std::fs::write(image(r, 2), png_rgb16(40, 30))?),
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
        copy_tree(wk, &root)?;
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
    Ok(cases)
}
