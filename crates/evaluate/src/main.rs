//! `liploc-evaluate`: recall@K report from a top-K file, or `liploc-evaluate table` of
//! several reports.

use anyhow::{bail, Context};
use clap::{Parser, Subcommand};
use liploc_cli::{one_of, usage, QuietArg};
use liploc_core::embeddings::{Embeddings, Modality, TopK};
use liploc_core::frames::FramesReader;
use liploc_core::names::Named;
use liploc_core::provenance::{hash_file, InputHash};
use liploc_evaluate::{
    combined_table, recall_at_k, strip, DirectionReport, Distance, Report, MAX_K, REPORT_FORMAT,
};
use liploc_io::atomic::write_atomic;
use liploc_metrics::plot::{line_plot_svg, Series};
use std::path::{Path, PathBuf};

#[derive(Parser, Debug)]
#[command(
    name = "liploc-evaluate",
    version,
    about = "Recall@K at a distance threshold from retrievals; writes report.json, report.md, recall.svg",
    after_help = "Examples:\n  \
liploc-evaluate --topk topk/08.2d3d.topk.safetensors --query emb/08.camera.emb.safetensors \\\n      \
--database emb/08.lidar.emb.safetensors --out reports/08.2d3d\n  \
liploc-evaluate table reports/08.2d3d reports/08.3d2d --out tables/exp.md\n\n\
--distance ground (default) is the ground-plane distance on the dataset's axes (KITTI camera\n\
x, z; KITTI-360 world x, y); release reproduces the authors' code (translation y, z).",
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    evaluate: Args,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Combine reports into one Markdown table.
    Table(TableArgs),
}

#[derive(clap::Args, Debug)]
struct Args {
    /// Top-K retrievals (liploc.topk/1) of the query embeddings in the database.
    #[arg(long, required = true, value_name = "FILE")]
    topk: Option<PathBuf>,
    /// The query embeddings the top-K file was computed from (they carry the positions).
    #[arg(long, required = true, value_name = "FILE")]
    query: Option<PathBuf>,
    /// The database embeddings the top-K file was computed from.
    #[arg(long, required = true, value_name = "FILE")]
    database: Option<PathBuf>,
    /// A retrieval is correct within this many metres.
    #[arg(long, default_value_t = 20.0, value_name = "M")]
    threshold: f64,
    /// How the distance between two frames is measured.
    #[arg(long, default_value = "ground", value_parser = one_of::<Distance>())]
    distance: Distance,
    /// Report directory (written whole: a temporary directory renamed into place).
    #[arg(long, required = true, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Experiment name shown in tables (default: the query sequence).
    #[arg(long)]
    name: Option<String>,
    /// The paper's R@1,R@5,R@20 for this experiment, shown beside ours.
    #[arg(long, value_delimiter = ',', value_name = "R1,R5,R20")]
    reference: Option<Vec<f64>>,
    /// A second top-K of the same query and database, computed with --similarity dot:
    /// adds the release's scoring (dot product, translation y and z) to the report, the
    /// numbers the paper's are comparable to.
    #[arg(long, value_name = "FILE")]
    release_topk: Option<PathBuf>,
    /// Evaluate queries and a database of different datasets or ground axes (refused by
    /// default: their positions are not comparable).
    #[arg(long)]
    allow_mixed_datasets: bool,
    /// Frames file of the query sequence: with --database-frames, adds a picture strip.
    #[arg(long, value_name = "FILE")]
    query_frames: Option<PathBuf>,
    /// Frames file of the database sequence (for the picture strip).
    #[arg(long, value_name = "FILE")]
    database_frames: Option<PathBuf>,
    #[command(flatten)]
    quiet: QuietArg,
}

#[derive(clap::Args, Debug)]
struct TableArgs {
    /// Markdown file to write (default: standard output).
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    /// Report directories (or their report.json files).
    #[arg(required = true, value_name = "REPORT")]
    reports: Vec<PathBuf>,
}

/// The required paths of the evaluation mode.
struct Paths {
    topk: PathBuf,
    query: PathBuf,
    database: PathBuf,
    out: PathBuf,
}

fn direction(q: Modality, d: Modality) -> String {
    match (q, d) {
        (Modality::Camera, Modality::Lidar) => "2D->3D".into(),
        (Modality::Lidar, Modality::Camera) => "3D->2D".into(),
        (a, b) => format!("{}->{}", a.name(), b.name()),
    }
}

fn tile_rgb(data: &[u8], w: u32, h: u32, out_w: u32, out_h: u32) -> image::RgbImage {
    let img = image::RgbImage::from_raw(w, h, data.to_vec()).expect("sized");
    image::imageops::resize(&img, out_w, out_h, image::imageops::FilterType::Triangle)
}

fn tile_range(r: &liploc_core::frames::RangeImage, out_w: u32, out_h: u32) -> image::RgbImage {
    let g = liploc_lidar::render_u8(r, liploc_lidar::EmptyPixel::Zero);
    let rgb: Vec<u8> = g.iter().flat_map(|&v| [v, v, v]).collect();
    let img = image::RgbImage::from_raw(r.width, r.height, rgb).expect("sized");
    image::imageops::resize(&img, out_w, out_h, image::imageops::FilterType::Nearest)
}

/// Rows of: query | top-1 retrieval (green border if within the threshold, red if not) |
/// the nearest database frame by position (ground truth), each labelled under it with its
/// frame number and, for the two database frames, the distance from the query
/// ([`liploc_evaluate::strip::StripRow::labels`]).
fn strip(
    a: &Args,
    q: &Embeddings,
    d: &Embeddings,
    topk: &TopK,
    report: &Report,
    dir: &Path,
) -> anyhow::Result<()> {
    let (Some(qf), Some(df)) = (&a.query_frames, &a.database_frames) else {
        return Ok(());
    };
    let (qr, dr) = (FramesReader::open(qf)?, FramesReader::open(df)?);
    let posed: Vec<usize> = (0..q.len())
        .filter(|&i| q.positions[i][0].is_finite())
        .collect();
    let rows = posed.len().min(5);
    if rows == 0 {
        return Ok(());
    }
    let (cw, ch, rw, rh, pad) = (120u32, 120u32, 300u32, 64u32, 6u32);
    let (scale, gap) = (2, 4);
    let label_h = gap + strip::text_height(scale);
    let tile_w = |m: Modality| if m == Modality::Camera { cw } else { rw };
    let width = tile_w(q.modality) + 2 * tile_w(d.modality) + 4 * pad;
    let row_h = ch.max(rh) + label_h + pad;
    let height = rows as u32 * row_h + pad;
    let mut canvas = image::RgbImage::from_pixel(width, height, image::Rgb([255, 255, 255]));
    let axes = q.ground_axes;
    for r in 0..rows {
        let qi = posed[r * posed.len() / rows];
        let top = topk.index[qi * topk.k];
        if top < 0 {
            continue;
        }
        let qpos = q.positions[qi];
        let gt = (0..d.len())
            .filter(|&j| d.positions[j][0].is_finite())
            .min_by(|&x, &y| {
                report
                    .distance
                    .between(&qpos, &d.positions[x], axes)
                    .total_cmp(&report.distance.between(&qpos, &d.positions[y], axes))
            })
            .unwrap_or(0);
        let top1_m = report
            .distance
            .between(&qpos, &d.positions[top as usize], axes);
        let correct = top1_m <= report.threshold_m;
        let labels = strip::StripRow {
            query_frame: q.frames[qi],
            top1_frame: d.frames[top as usize],
            top1_m,
            nearest_frame: d.frames[gt],
            nearest_m: report.distance.between(&qpos, &d.positions[gt], axes),
        }
        .labels();
        let y = pad + r as u32 * row_h;
        let mut x = pad;
        let render =
            |reader: &FramesReader, m: Modality, frame: i64| -> anyhow::Result<image::RgbImage> {
                let f = reader.frame(frame as u64)?;
                Ok(match m {
                    Modality::Camera => {
                        tile_rgb(&f.camera.data, f.camera.width, f.camera.height, cw, ch)
                    }
                    Modality::Lidar => tile_range(&f.range, rw, rh),
                })
            };
        let tiles = [
            (render(&qr, q.modality, q.frames[qi])?, None),
            (
                render(&dr, d.modality, d.frames[top as usize])?,
                Some(correct),
            ),
            (render(&dr, d.modality, d.frames[gt])?, None),
        ];
        for ((t, mark), label) in tiles.into_iter().zip(labels) {
            if let Some(ok) = mark {
                let c = if ok {
                    image::Rgb([0, 180, 0])
                } else {
                    image::Rgb([220, 0, 0])
                };
                for yy in y.saturating_sub(3)..(y + t.height() + 3).min(height) {
                    for xx in x.saturating_sub(3)..(x + t.width() + 3).min(width) {
                        canvas.put_pixel(xx, yy, c);
                    }
                }
            }
            image::imageops::overlay(&mut canvas, &t, x as i64, y as i64);
            strip::draw_text(&mut canvas, x, y + t.height() + gap, &label, scale);
            x += t.width() + pad;
        }
    }
    let mut png = Vec::new();
    canvas.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    write_atomic(&dir.join("strip.png"), &png)?;
    Ok(())
}

/// The first (up to) [`MAX_K`] rows of each query of `topk`, checked against the database.
fn topk_rows(topk: &TopK, path: &Path, db_len: usize, db: &Path) -> anyhow::Result<Vec<Vec<i64>>> {
    let k = topk.k.min(MAX_K);
    let rows: Vec<Vec<i64>> = topk
        .index
        .chunks_exact(topk.k)
        .map(|c| c[..k].to_vec())
        .collect();
    if rows.iter().flatten().any(|&r| r >= db_len as i64) {
        bail!(
            "{} points at database rows beyond {}",
            path.display(),
            db.display()
        );
    }
    if rows.is_empty() {
        bail!("{}: no queries", path.display());
    }
    Ok(rows)
}

/// `--out` may be new, or a previous liploc report (its `report.json` says so); anything
/// else (a folder of other reports, notes, a file) is refused before any work is done.
fn check_replaceable(out: &Path) -> anyhow::Result<()> {
    if !out.exists() {
        return Ok(());
    }
    let report = out.join("report.json");
    let is_report = liploc_io::atomic::holds_format(out, "report.json", "liploc.report");
    if is_report {
        return Ok(());
    }
    Err(usage(format!(
        "--out {} exists and is not a liploc report (no {} of format liploc.report); \
         give a new directory, e.g. {}",
        out.display(),
        report.display(),
        out.join("report").display()
    )))
}

fn run_evaluate(a: Args, p: Paths) -> anyhow::Result<String> {
    check_replaceable(&p.out)?;
    let _writer = liploc_cli::lock_output(&p.out, "liploc-evaluate")?;
    // Each input's errors name the flag that gave it (the error itself names the file).
    let topk = TopK::read(&p.topk).context("--topk")?;
    let q = Embeddings::read(&p.query).context("--query")?;
    let d = Embeddings::read(&p.database).context("--database")?;
    let (qh, dh) = (hash_file(&p.query)?, hash_file(&p.database)?);
    if topk.query_hash != qh || topk.database_hash != dh {
        bail!(
            "{} was not computed from {} and {} (their hashes differ from the ones it records)",
            p.topk.display(),
            p.query.display(),
            p.database.display()
        );
    }
    if topk.queries != q.len() {
        bail!(
            "{} has {} queries but {} has {}",
            p.topk.display(),
            topk.queries,
            p.query.display(),
            q.len()
        );
    }
    if d.is_empty() {
        bail!("{}: empty database", p.database.display());
    }
    if q.positions.iter().all(|p| !p[0].is_finite()) {
        bail!(
            "{}: no query has a pose; nothing to evaluate",
            p.query.display()
        );
    }
    if let Some(r) = &a.reference {
        if r.len() != 3 {
            return Err(usage("--reference wants three numbers: R@1,R@5,R@20"));
        }
    }
    if (q.dataset != d.dataset || q.ground_axes != d.ground_axes) && !a.allow_mixed_datasets {
        return Err(usage(format!(
            "{} is {} (ground axes {:?}) but {} is {} (ground axes {:?}): their positions do not compare; \
             pass --allow-mixed-datasets if they share a world frame",
            p.query.display(),
            q.dataset,
            q.ground_axes,
            p.database.display(),
            d.dataset,
            d.ground_axes
        )));
    }
    let rows = topk_rows(&topk, &p.topk, d.len(), &p.database)?;
    let k = rows[0].len();
    let recall = recall_at_k(
        &q.positions,
        &d.positions,
        &rows,
        k,
        a.threshold,
        a.distance,
        q.ground_axes,
    );
    let release_recall = match &a.release_topk {
        None => None,
        Some(path) => {
            let t = TopK::read(path)?;
            if t.query_hash != qh || t.database_hash != dh || t.queries != q.len() {
                bail!(
                    "{} was not computed from {} and {}",
                    path.display(),
                    p.query.display(),
                    p.database.display()
                );
            }
            if t.similarity != "dot" {
                bail!(
                    "{}: similarity {}, but the release scores with the raw dot product (liploc-retrieve --similarity dot)",
                    path.display(),
                    t.similarity
                );
            }
            let rows = topk_rows(&t, path, d.len(), &p.database)?;
            Some(recall_at_k(
                &q.positions,
                &d.positions,
                &rows,
                rows[0].len(),
                a.threshold,
                Distance::Release,
                q.ground_axes,
            ))
        }
    };
    let dir_name = direction(q.modality, d.modality);
    let report = Report {
        format: REPORT_FORMAT.into(),
        name: a.name.clone().unwrap_or_else(|| q.sequence.clone()),
        threshold_m: a.threshold,
        distance: a.distance,
        distance_description: a.distance.describe(q.ground_axes),
        directions: vec![DirectionReport {
            direction: dir_name.clone(),
            dataset: q.dataset.clone(),
            sequence: q.sequence.clone(),
            database_sequence: d.sequence.clone(),
            recall: recall.clone(),
            release_recall,
        }],
        reference: a.reference.as_ref().map(|r| [r[0], r[1], r[2]]),
        inputs: vec![
            InputHash {
                path: p.topk.display().to_string(),
                blake3: hash_file(&p.topk)?,
            },
            InputHash {
                path: p.query.display().to_string(),
                blake3: qh,
            },
            InputHash {
                path: p.database.display().to_string(),
                blake3: dh,
            },
        ]
        .into_iter()
        .chain(match &a.release_topk {
            Some(path) => Some(InputHash {
                path: path.display().to_string(),
                blake3: hash_file(path)?,
            }),
            None => None,
        })
        .collect(),
        tool_version: env!("CARGO_PKG_VERSION").into(),
    };
    // Built in a fresh directory, then swapped in whole: at every instant one complete
    // report is at --out.
    liploc_io::atomic::write_dir(&p.out, |tmp| -> anyhow::Result<()> {
        write_atomic(
            &tmp.join("report.json"),
            serde_json::to_string_pretty(&report)?.as_bytes(),
        )?;
        write_atomic(&tmp.join("report.md"), report.markdown().as_bytes())?;
        let curve = |v: &[f64]| {
            v.iter()
                .enumerate()
                .map(|(i, r)| ((i + 1) as f64, *r))
                .collect::<Vec<_>>()
        };
        let retrieved = format!("{dir_name}, within {} m", a.threshold);
        let svg = line_plot_svg(
            &format!("{} recall@K at {} m", report.name, a.threshold),
            "K (top retrievals considered)",
            "recall (share of queries)",
            &[
                Series {
                    name: &retrieved,
                    points: curve(&recall.recall),
                },
                Series {
                    name: "chance (random order)",
                    points: curve(&recall.chance),
                },
            ],
            false,
        );
        write_atomic(&tmp.join("recall.svg"), svg.as_bytes())?;
        strip(&a, &q, &d, &topk, &report, tmp)
    })?;
    let r = |i: usize| recall.recall.get(i).copied().unwrap_or(f64::NAN);
    Ok(format!(
        "wrote {}: {} {} R@1 {:.3} R@5 {:.3} R@20 {:.3} (chance R@1 {:.3}) over {} queries ({} without pose skipped), {} m, {}",
        p.out.display(), report.name, dir_name, r(0), r(4), r(19), recall.chance[0], recall.queries_evaluated,
        recall.queries_without_pose, a.threshold, report.distance_description
    ))
}

fn table(a: TableArgs) -> anyhow::Result<()> {
    let mut reports = Vec::new();
    for p in &a.reports {
        let path = if p.is_dir() {
            p.join("report.json")
        } else {
            p.clone()
        };
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let v: serde_json::Value = serde_json::from_slice(&bytes)
            .with_context(|| format!("{} is not a liploc report (not JSON)", path.display()))?;
        // The format first, so a report of another version is named as such.
        let found = v["format"].as_str().unwrap_or("none");
        if found != REPORT_FORMAT {
            bail!(
                "{}: format {found}, expected {REPORT_FORMAT}",
                path.display()
            );
        }
        let r: Report = serde_json::from_value(v)
            .with_context(|| format!("{} is not a liploc report", path.display()))?;
        reports.push(r);
    }
    let t = combined_table(&reports);
    match &a.out {
        Some(out) => write_atomic(out, t.as_bytes())?,
        None => print!("{t}"),
    }
    Ok(())
}

fn run(cli: Cli) -> anyhow::Result<()> {
    if let Some(Command::Table(t)) = cli.command {
        return table(t);
    }
    let a = cli.evaluate;
    let p = match (&a.topk, &a.query, &a.database, &a.out) {
        (Some(topk), Some(query), Some(database), Some(out)) => Paths {
            topk: topk.clone(),
            query: query.clone(),
            database: database.clone(),
            out: out.clone(),
        },
        _ => return Err(usage("--topk, --query, --database and --out are required")),
    };
    let quiet = a.quiet.quiet;
    let line = run_evaluate(a, p)?;
    if !quiet {
        eprintln!("{line}");
    }
    Ok(())
}

liploc_cli::stage_main!("liploc-evaluate", Cli, run);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_is_a_subcommand() {
        let c =
            Cli::try_parse_from(["liploc-evaluate", "table", "r1", "r2", "--out", "t.md"]).unwrap();
        assert!(matches!(c.command, Some(Command::Table(ref t)) if t.reports.len() == 2));
        let e = Cli::try_parse_from(["liploc-evaluate", "--distance", "manhattan"]).unwrap_err();
        assert_eq!(e.exit_code(), 2);
    }
}
