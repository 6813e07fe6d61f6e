//! Peak memory against input size: a frames file grown to N frames (its frames repeated
//! under new frame numbers), then `liploc-embed` (both modalities), `liploc-embed map` and
//! `liploc-retrieve` run on it, each child's peak resident set read from the kernel
//! (`wait4`'s `ru_maxrss`). Streaming stages stay flat as N grows.

use anyhow::{bail, Context, Result};
use liploc_core::frames::{Frame, FramesReader, FramesWriter};
use std::path::{Path, PathBuf};
use std::process::Command;

/// One stage at one size.
#[derive(Debug, Clone)]
pub struct Peak {
    pub stage: String,
    pub frames: usize,
    pub peak_mib: f64,
    pub seconds: f64,
}

/// Write `out` with `n` frames: those of `source` again and again, numbered 0..n, 100 ms
/// apart, under `source`'s metadata (so a checkpoint trained on such frames accepts it).
pub fn grow_frames(source: &Path, n: usize, out: &Path) -> Result<()> {
    let reader = FramesReader::open(source)?;
    let frames: Vec<Frame> = reader.iter().collect::<liploc_core::Result<_>>()?;
    if frames.is_empty() {
        bail!("{} holds no frames", source.display());
    }
    let mut w = FramesWriter::create(out)?;
    for a in reader.attachments()? {
        w.attach(&a.name, &a.media_type, &a.data)?;
    }
    for i in 0..n {
        let mut f = frames[i % frames.len()].clone();
        f.index = i as u64;
        f.timestamp_ns = i as u64 * 100_000_000;
        w.write_frame(&f)?;
    }
    w.finish(reader.meta().clone())?;
    Ok(())
}

/// Run `command` to its end; its peak resident set (MiB) and wall seconds.
pub fn peak_of(mut command: Command) -> Result<(f64, f64)> {
    let start = std::time::Instant::now();
    let child = command
        .stdout(std::process::Stdio::null())
        .spawn()
        .context("starting a stage")?;
    let mut status = 0;
    // SAFETY: an all-zero rusage is a valid value; wait4 fills it for our own child.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let pid = unsafe { libc::wait4(child.id() as i32, &mut status, 0, &mut usage) };
    if pid < 0 {
        bail!("wait4: {}", std::io::Error::last_os_error());
    }
    if !(libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0) {
        bail!("{command:?} failed (status {status})");
    }
    // Linux reports ru_maxrss in KiB.
    Ok((
        usage.ru_maxrss as f64 / 1024.0,
        start.elapsed().as_secs_f64(),
    ))
}

/// Every stage at every size; `work` holds the grown files and outputs.
pub fn measure(
    bin: &Path,
    source: &Path,
    checkpoint: &Path,
    sizes: &[usize],
    work: &Path,
) -> Result<Vec<Peak>> {
    std::fs::create_dir_all(work)?;
    let mut peaks = Vec::new();
    let exe = |name: &str| bin.join(name);
    let query_frames = work.join("query.mcap");
    grow_frames(source, sizes[0], &query_frames)?;
    let query = work.join("query.camera.emb.safetensors");
    let mut c = Command::new(exe("liploc-embed"));
    c.args(["--modality", "camera", "-q", "--checkpoint"])
        .arg(checkpoint)
        .arg("--frames")
        .arg(&query_frames)
        .arg("--out")
        .arg(&query);
    peak_of(c)?;
    for &n in sizes {
        let frames = work.join(format!("frames-{n}.mcap"));
        grow_frames(source, n, &frames)?;
        let mut run = |stage: &str, c: Command| -> Result<()> {
            let (peak_mib, seconds) = peak_of(c).with_context(|| format!("{stage} at {n}"))?;
            peaks.push(Peak {
                stage: stage.into(),
                frames: n,
                peak_mib,
                seconds,
            });
            Ok(())
        };
        let out = |name: &str| work.join(format!("{name}-{n}"));
        for modality in ["camera", "lidar"] {
            let mut c = Command::new(exe("liploc-embed"));
            c.args(["--modality", modality, "-q", "--checkpoint"])
                .arg(checkpoint)
                .arg("--frames")
                .arg(&frames)
                .arg("--out")
                .arg(out(&format!("{modality}.emb.safetensors")));
            run(&format!("embed ({modality})"), c)?;
        }
        let mut c = Command::new(exe("liploc-embed"));
        c.args(["map", "-q", "--checkpoint"])
            .arg(checkpoint)
            .arg("--frames")
            .arg(&frames)
            .arg("--out")
            .arg(out("map.safetensors"));
        run("embed map", c)?;
        let mut c = Command::new(exe("liploc-retrieve"));
        c.args(["--k", "25", "-q", "--query"])
            .arg(&query)
            .arg("--database")
            .arg(out("lidar.emb.safetensors"))
            .arg("--out")
            .arg(out("topk.safetensors"));
        run(&format!("retrieve ({} queries)", sizes[0]), c)?;
        std::fs::remove_file(&frames)?;
    }
    Ok(peaks)
}

/// The table: one row per stage, one column per size, with the ratio to the smallest.
pub fn markdown(peaks: &[Peak], sizes: &[usize]) -> String {
    let mut stages: Vec<&str> = Vec::new();
    for p in peaks {
        if !stages.contains(&p.stage.as_str()) {
            stages.push(&p.stage);
        }
    }
    let mut md = String::from("| stage |");
    for n in sizes {
        md += &format!(" {n} frames: peak MiB (s) |");
    }
    md += " largest / smallest |\n| --- |";
    md += &" --- |".repeat(sizes.len() + 1);
    md += "\n";
    for s in stages {
        let row: Vec<&Peak> = peaks.iter().filter(|p| p.stage == s).collect();
        md += &format!("| {s} |");
        for p in &row {
            md += &format!(" {:.0} ({:.1}) |", p.peak_mib, p.seconds);
        }
        let ratio = row.last().map(|l| l.peak_mib).unwrap_or(f64::NAN)
            / row.first().map(|f| f.peak_mib).unwrap_or(f64::NAN);
        md += &format!(" {ratio:.2} |\n");
    }
    md
}

/// Default scratch folder beside the system's temporary files.
pub fn default_work() -> PathBuf {
    std::env::temp_dir().join("liploc-memory")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_grown_file_repeats_the_frames_under_new_numbers_and_the_same_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let (small, big) = (dir.path().join("s.mcap"), dir.path().join("b.mcap"));
        liploc_testkit::frames_file(&small, 3, 1, true);
        grow_frames(&small, 8, &big).unwrap();
        let (s, b) = (
            FramesReader::open(&small).unwrap(),
            FramesReader::open(&big).unwrap(),
        );
        assert_eq!(b.meta().frame_indices, (0..8).collect::<Vec<u64>>());
        assert_eq!(b.meta().preprocessing, s.meta().preprocessing);
        let sf: Vec<Frame> = s.iter().map(|f| f.unwrap()).collect();
        for (i, f) in b.iter().enumerate() {
            let f = f.unwrap();
            assert_eq!(
                (f.index, f.timestamp_ns),
                (i as u64, i as u64 * 100_000_000)
            );
            assert_eq!((&f.camera, &f.range), (&sf[i % 3].camera, &sf[i % 3].range));
        }
    }

    #[test]
    fn the_table_gives_the_largest_over_the_smallest() {
        let peak = |stage: &str, frames, peak_mib| Peak {
            stage: stage.into(),
            frames,
            peak_mib,
            seconds: 1.0,
        };
        let md = markdown(
            &[peak("embed", 10, 100.0), peak("embed", 100, 150.0)],
            &[10, 100],
        );
        assert!(
            md.contains("| embed | 100 (1.0) | 150 (1.0) | 1.50 |"),
            "{md}"
        );
    }
}
