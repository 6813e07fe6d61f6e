//! Peak memory against input size: a frames file grown to N frames (its frames repeated
//! under new frame numbers), then `liploc-embed` (both modalities), `liploc-embed map` and
//! `liploc-retrieve` run on it, and (given a KITTI odometry drive) the drive grown to N
//! frames the same way and `liploc-preprocess` run on it; each child's peak resident set
//! read from the kernel (`wait4`'s `ru_maxrss`). Streaming stages stay flat as N grows.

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

/// Write KITTI odometry sequence `seq` under `out` with `n` frames: the scans and images
/// of `source`'s sequence `seq` again and again (hard links where the file system allows,
/// copies otherwise), numbered 0..n, 100 ms apart, each with its source frame's pose.
pub fn grow_kitti(source: &Path, seq: &str, n: usize, out: &Path) -> Result<()> {
    let (from, to) = (
        source.join("sequences").join(seq),
        out.join("sequences").join(seq),
    );
    let mut scans: Vec<PathBuf> = std::fs::read_dir(from.join("velodyne"))
        .with_context(|| format!("{}: not a KITTI odometry sequence", from.display()))?
        .map(|e| e.map(|e| e.path()))
        .collect::<std::io::Result<_>>()?;
    scans.sort();
    if scans.is_empty() {
        bail!("{} holds no scans", from.join("velodyne").display());
    }
    let poses: Vec<String> =
        std::fs::read_to_string(source.join("poses").join(format!("{seq}.txt")))?
            .lines()
            .map(str::to_owned)
            .collect();
    let _ = std::fs::remove_dir_all(out);
    for d in ["velodyne", "image_2"] {
        std::fs::create_dir_all(to.join(d))?;
    }
    std::fs::create_dir_all(out.join("poses"))?;
    std::fs::copy(from.join("calib.txt"), to.join("calib.txt"))?;
    let (mut times, mut pose_lines) = (String::new(), String::new());
    for i in 0..n {
        let scan = &scans[i % scans.len()];
        let stem = scan
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or_default();
        let frame: usize = stem
            .parse()
            .with_context(|| format!("{}: not a frame number", scan.display()))?;
        let image = from.join("image_2").join(format!("{stem}.png"));
        for (src, dst) in [
            (scan.clone(), to.join(format!("velodyne/{i:06}.bin"))),
            (image, to.join(format!("image_2/{i:06}.png"))),
        ] {
            if std::fs::hard_link(&src, &dst).is_err() {
                std::fs::copy(&src, &dst).with_context(|| format!("copying {}", src.display()))?;
            }
        }
        times += &format!("{:.6e}\n", i as f64 * 0.1);
        let pose = poses
            .get(frame)
            .with_context(|| format!("no pose for frame {frame} of sequence {seq}"))?;
        pose_lines += pose;
        pose_lines.push('\n');
    }
    std::fs::write(to.join("times.txt"), times)?;
    std::fs::write(out.join("poses").join(format!("{seq}.txt")), pose_lines)?;
    Ok(())
}

/// Run `command` to its end; its peak resident set (MiB) and wall seconds. The kernel
/// counts in a child's peak the resident set of the process that started it (exec keeps
/// the larger of the two), so the child is started by a fresh, small process: this
/// program again, as [`launch`] (`--measure-child`), which reports the child's peak.
pub fn peak_of(command: Command) -> Result<(f64, f64)> {
    let start = std::time::Instant::now();
    let out = Command::new(std::env::current_exe()?)
        .arg("--measure-child")
        .arg(command.get_program())
        .args(command.get_args())
        .stderr(std::process::Stdio::inherit())
        .output()
        .context("starting a stage")?;
    let text = String::from_utf8_lossy(&out.stdout);
    let kib: f64 = text
        .lines()
        .find_map(|l| l.strip_prefix("maxrss_kib "))
        .and_then(|v| v.trim().parse().ok())
        .with_context(|| format!("{command:?} failed ({})", out.status))?;
    Ok((kib / 1024.0, start.elapsed().as_secs_f64()))
}

/// Run `argv` to its end and print its peak resident set (`maxrss_kib N`) on stdout; the
/// stage's own output goes to the null device. Fails if the stage does.
pub fn launch(argv: &[std::ffi::OsString]) -> Result<()> {
    let (program, args) = argv.split_first().context("no command to measure")?;
    let child = Command::new(program)
        .args(args)
        .stdout(std::process::Stdio::null())
        .spawn()
        .with_context(|| format!("starting {}", program.to_string_lossy()))?;
    let mut status = 0;
    // SAFETY: an all-zero rusage is a valid value; wait4 fills it for our own child.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let pid = unsafe { libc::wait4(child.id() as i32, &mut status, 0, &mut usage) };
    if pid < 0 {
        bail!("wait4: {}", std::io::Error::last_os_error());
    }
    if !(libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0) {
        bail!("{argv:?} failed (status {status})");
    }
    // Linux reports ru_maxrss in KiB.
    println!("maxrss_kib {}", usage.ru_maxrss);
    Ok(())
}

/// Every stage at every size; `work` holds the grown files and outputs.
/// `kitti`: a KITTI odometry root and sequence to grow for `liploc-preprocess`.
pub fn measure(
    bin: &Path,
    source: &Path,
    checkpoint: &Path,
    kitti: Option<(&Path, &str)>,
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
        if let Some((root, seq)) = kitti {
            let grown = work.join(format!("kitti-{n}"));
            grow_kitti(root, seq, n, &grown)?;
            let mut c = Command::new(exe("liploc-preprocess"));
            c.args(["--dataset", "kitti", "-q", "--sequence", seq, "--root"])
                .arg(&grown)
                .arg("--out")
                .arg(out("preprocessed.mcap"));
            run("preprocess", c)?;
            std::fs::remove_dir_all(&grown)?;
            std::fs::remove_file(out("preprocessed.mcap"))?;
        }
    }
    Ok(peaks)
}

/// `liploc-preprocess --dataset rosbag` on synthetic ROS 2 bags of each size (frames;
/// about 2.3 MB a frame with raw camera images): the bag is streamed, so its peak should
/// not grow with the bag. Returns the peaks and each bag's size in bytes.
pub fn measure_bags(bin: &Path, sizes: &[usize], work: &Path) -> Result<(Vec<Peak>, Vec<u64>)> {
    std::fs::create_dir_all(work)?;
    let (mut peaks, mut bytes) = (Vec::new(), Vec::new());
    for &n in sizes {
        let root = work.join(format!("bag-{n}"));
        let _ = std::fs::remove_dir_all(&root);
        let o = Command::new(bin.join("liploc-synth"))
            .args([
                "--layout",
                "rosbag",
                "--sequences",
                "drive",
                "-q",
                "--frame-count",
            ])
            .arg(n.to_string())
            .arg("--out")
            .arg(&root)
            .output()?;
        if !o.status.success() {
            bail!("liploc-synth: {}", String::from_utf8_lossy(&o.stderr));
        }
        let bag = root.join("drive.mcap");
        bytes.push(std::fs::metadata(&bag)?.len());
        let out = work.join(format!("bag-frames-{n}.mcap"));
        let mut c = Command::new(bin.join("liploc-preprocess"));
        c.args(["--dataset", "rosbag", "--pose-topic", "/tf", "-q", "--bag"])
            .arg(&bag)
            .arg("--out")
            .arg(&out);
        let (peak_mib, seconds) =
            peak_of(c).with_context(|| format!("preprocess of a {n}-frame bag"))?;
        peaks.push(Peak {
            stage: "preprocess (rosbag)".into(),
            frames: n,
            peak_mib,
            seconds,
        });
        std::fs::remove_dir_all(&root)?;
        std::fs::remove_file(&out)?;
    }
    Ok((peaks, bytes))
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
    fn a_grown_drive_repeats_scans_images_and_poses_under_new_numbers() {
        let dir = tempfile::tempdir().unwrap();
        let src = dir.path().join("src");
        let seq = src.join("sequences/05");
        for d in ["velodyne", "image_2"] {
            std::fs::create_dir_all(seq.join(d)).unwrap();
        }
        std::fs::create_dir_all(src.join("poses")).unwrap();
        std::fs::write(seq.join("calib.txt"), "P0: 1\n").unwrap();
        for i in 0..2 {
            std::fs::write(seq.join(format!("velodyne/{i:06}.bin")), [i as u8; 16]).unwrap();
            std::fs::write(seq.join(format!("image_2/{i:06}.png")), [10 + i as u8]).unwrap();
        }
        std::fs::write(src.join("poses/05.txt"), "pose zero\npose one\n").unwrap();
        let out = dir.path().join("out");
        grow_kitti(&src, "05", 5, &out).unwrap();
        let to = out.join("sequences/05");
        for i in 0..5 {
            assert_eq!(
                std::fs::read(to.join(format!("velodyne/{i:06}.bin"))).unwrap(),
                [(i % 2) as u8; 16]
            );
            assert_eq!(
                std::fs::read(to.join(format!("image_2/{i:06}.png"))).unwrap(),
                [10 + (i % 2) as u8]
            );
        }
        let poses = std::fs::read_to_string(out.join("poses/05.txt")).unwrap();
        assert_eq!(
            poses.lines().collect::<Vec<_>>(),
            [
                "pose zero",
                "pose one",
                "pose zero",
                "pose one",
                "pose zero"
            ]
        );
        let times: Vec<f64> = std::fs::read_to_string(to.join("times.txt"))
            .unwrap()
            .lines()
            .map(|l| l.parse().unwrap())
            .collect();
        assert_eq!(times, [0.0, 0.1, 0.2, 0.3, 0.4]);
        assert!(to.join("calib.txt").is_file());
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
