//! `liploc-memory --large-map N`: liploc-localize on a map of N entries (a city's, where a
//! KITTI drive is a few thousand): its start-up (the map read and its index made ready),
//! the per-image embedding and search, the whole process's wall time and peak resident
//! memory, with the exact search and with the saved IVF index (f32 and f16), the first
//! run (which builds the index) and the next (which reads it).
//!
//! The map's vectors are drives of 1 000 entries, each a random walk on the unit sphere
//! (each step a small random turn), so that an index sees neighbour structure; the map is
//! stamped with the run's weights so liploc-localize accepts it. The queries are the
//! camera images of a frames file, embedded by the run.

use crate::memory::peak_of;
use anyhow::{Context, Result};
use liploc_core::map::{Map, MapDrive};
use liploc_core::pose::Pose;
use liploc_core::provenance::{hash_file, Provenance};
use liploc_core::rng::Rng;
use std::path::Path;
use std::process::Command;

const DRIVE: usize = 1000;

/// One measured run of liploc-localize.
pub struct LocalizeRun {
    pub label: String,
    pub process_s: f64,
    pub open_s: f64,
    pub embed_ms_per_image: f64,
    pub search_ms_per_image: f64,
    pub peak_mib: f64,
}

fn normal(rng: &mut Rng) -> f32 {
    let (u, v) = (rng.f().max(1e-300), rng.f());
    ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
}

fn unit(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter_mut().for_each(|x| *x /= n);
}

/// Writes a map of `n` entries of `dim` made by the weights `checkpoint_hash` to `path`, a
/// drive at a time: this process stays small, which matters because a measured child's
/// peak counts the resident set of the process that started it.
pub fn write_synthetic_map(path: &Path, n: usize, dim: usize, checkpoint_hash: &str) -> Result<()> {
    let drives = n.div_ceil(DRIVE);
    let header = Map {
        dim,
        vectors: Vec::new(),
        frames: Vec::new(),
        drive_of: Vec::new(),
        poses: Vec::new(),
        drives: (0..drives)
            .map(|d| MapDrive {
                dataset: "synthetic".into(),
                sequence: format!("{d:04}"),
                frames_blake3: String::new(),
            })
            .collect(),
        checkpoint_hash: checkpoint_hash.into(),
        model: serde_json::Value::Null,
        normalized: true,
        ground_axes: [0, 2],
        provenance: Provenance::new(
            "liploc-memory",
            env!("CARGO_PKG_VERSION"),
            serde_json::json!({ "large_map": n, "walk": "random turn per entry" }),
        ),
    };
    let mut stream = header.stream_to(path, n)?;
    let mut rng = Rng::new(11);
    let mut v = vec![0f32; dim];
    for d in 0..drives {
        let len = DRIVE.min(n - d * DRIVE);
        let mut vectors = Vec::with_capacity(len * dim);
        for f in 0..len {
            if f == 0 {
                v.iter_mut().for_each(|x| *x = normal(&mut rng));
            } else {
                v.iter_mut()
                    .for_each(|x| *x += 0.32 * normal(&mut rng) / (dim as f32).sqrt());
            }
            unit(&mut v);
            vectors.extend_from_slice(&v);
        }
        let frames: Vec<i64> = (0..len as i64).collect();
        let poses: Vec<Option<Pose>> = (0..len)
            .map(|f| {
                Some(Pose::from_translation_quaternion(
                    [f as f64, 0.0, 20.0 * d as f64],
                    [0.0, 0.0, 0.0, 1.0],
                ))
            })
            .collect();
        stream.push(d, &vectors, &frames, &poses)?;
    }
    stream.commit()?;
    Ok(())
}

/// The measured runs on a map of `n` entries in `work`.
pub fn measure(
    bin: &Path,
    frames: &Path,
    checkpoint: &Path,
    n: usize,
    work: &Path,
) -> Result<Vec<LocalizeRun>> {
    std::fs::create_dir_all(work)?;
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(checkpoint.join("config.json"))?)
            .context("the run's config.json")?;
    let dim = config["train"]["model"]["projection_dim"]
        .as_u64()
        .context("config.json names no train.model.projection_dim")? as usize;
    let map_path = work.join(format!("large-{n}.map.safetensors"));
    let weights = hash_file(&checkpoint.join("model.safetensors"))?;
    write_synthetic_map(&map_path, n, dim, &weights)?;
    for stale in ["ivf", "f16.ivf"] {
        let _ = std::fs::remove_file(map_path.with_extension(format!("safetensors.{stale}")));
    }
    let half_index = map_path.with_extension("safetensors.f16.ivf");
    // One image of the frames file as a PNG: a single query, start-up and all.
    let first = liploc_core::frames::FramesReader::open(frames)?
        .iter()
        .next()
        .context("the frames file holds no frame")??;
    let png = work.join("query.png");
    let cam = &first.camera;
    image::RgbImage::from_raw(cam.width, cam.height, cam.data.clone())
        .context("the first camera image")?
        .save(&png)?;
    let one = |index: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = index.iter().map(|s| s.to_string()).collect();
        a.extend(["--images".into(), png.display().to_string()]);
        a
    };
    let half: Vec<String> = ["--index", "ivf", "--half", "--index-file"]
        .iter()
        .map(|s| s.to_string())
        .chain([half_index.display().to_string()])
        .collect();
    let runs: [(&str, Vec<String>); 7] = [
        ("exact", vec![]),
        (
            "ivf, first run (builds the index)",
            vec!["--index".into(), "ivf".into()],
        ),
        ("ivf, saved index", vec!["--index".into(), "ivf".into()]),
        ("ivf f16, first run", half.clone()),
        ("ivf f16, saved index", half),
        ("exact, one image", one(&[])),
        ("ivf, saved index, one image", one(&["--index", "ivf"])),
    ];
    let mut out = Vec::new();
    for (label, extra) in runs {
        let dest = work.join("localization");
        let mut c = Command::new(bin.join("liploc-localize"));
        c.arg("--checkpoint")
            .arg(checkpoint)
            .arg("--map")
            .arg(&map_path);
        if !extra.iter().any(|a| a == "--images") {
            c.arg("--frames").arg(frames);
        }
        c.arg("--out").arg(&dest).arg("-q").args(&extra);
        let (peak_mib, process_s) =
            peak_of(c).with_context(|| format!("liploc-localize, {label}"))?;
        let record: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dest.join("localization.json"))?)?;
        let t = &record["timing_s"];
        let queries = record["query_count"].as_f64().unwrap_or(1.0).max(1.0);
        let get = |k: &str| t[k].as_f64().unwrap_or(f64::NAN);
        out.push(LocalizeRun {
            label: label.into(),
            process_s,
            open_s: get("open"),
            embed_ms_per_image: 1e3 * get("embed") / queries,
            search_ms_per_image: 1e3 * get("search") / queries,
            peak_mib,
        });
    }
    std::fs::remove_file(&map_path)?;
    Ok(out)
}

/// The runs as a markdown table.
pub fn markdown(n: usize, runs: &[LocalizeRun]) -> String {
    let mut s = format!(
        "liploc-localize on a {n}-entry map (the frames file's images searched together; one image: its whole run)\n\n| run | process s | start-up s (map read, index ready) | embedding ms/image | search ms/image | peak MiB |\n| --- | ---: | ---: | ---: | ---: | ---: |\n"
    );
    for r in runs {
        s += &format!(
            "| {} | {:.2} | {:.3} | {:.2} | {:.3} | {:.0} |\n",
            r.label, r.process_s, r.open_s, r.embed_ms_per_image, r.search_ms_per_image, r.peak_mib
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_synthetic_map_walks_on_the_unit_sphere_in_drives() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.map.safetensors");
        write_synthetic_map(&p, 2500, 16, "abc").unwrap();
        let m = Map::read(&p).unwrap();
        assert_eq!(
            (m.len(), m.drives.len(), m.checkpoint_hash.as_str()),
            (2500, 3, "abc")
        );
        for (i, v) in m.vectors.chunks_exact(16).enumerate() {
            let n: f32 = v.iter().map(|x| x * x).sum();
            assert!((n - 1.0).abs() < 1e-5, "entry {i}");
        }
        let dot = |a: usize, b: usize| -> f32 {
            let (x, y) = (
                &m.vectors[a * 16..(a + 1) * 16],
                &m.vectors[b * 16..(b + 1) * 16],
            );
            x.iter().zip(y).map(|(x, y)| x * y).sum()
        };
        // Neighbours along a drive are alike; the first entries of two drives are not.
        assert!(dot(10, 11) > 0.9, "{}", dot(10, 11));
        assert!(dot(0, 1000) < 0.9);
        assert_eq!(
            (m.drive_of[999], m.drive_of[1000], m.frames[1001]),
            (0, 1, 1)
        );
        assert!(m.poses.iter().all(Option::is_some));
    }
}
