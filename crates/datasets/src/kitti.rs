//! KITTI odometry (`sequences/XX/{velodyne,image_2,calib.txt,times.txt}`, poses in
//! `poses/XX.txt`) and SemanticKITTI (poses in `sequences/XX/poses.txt`).

use crate::files::{list_dirs, numbered_files, pair, require_dir};
use crate::{poses, timestamps, CalibrationFile, DatasetKind, FrameSource, Sequence};
use liploc_core::names::Named;
use liploc_core::{Error, Result};
use std::path::Path;

/// A KITTI sequence's folder name: `8` -> `08` (the datasets' two digits); other names
/// unchanged. The one rule for liploc-synth's layout and this reader.
pub fn sequence_name(sequence: &str) -> String {
    match sequence.parse::<u32>() {
        Ok(n) if sequence.len() <= 2 => format!("{n:02}"),
        _ => sequence.to_string(),
    }
}

pub(crate) fn open(kind: DatasetKind, root: &Path, sequence: &str) -> Result<Sequence> {
    let layout = kind.name();
    let sequences = root.join("sequences");
    // A folder of exactly the given name wins (a layout that kept `0`), else the rule's.
    let id = if sequences.join(sequence).is_dir() {
        sequence.to_string()
    } else {
        sequence_name(sequence)
    };
    require_dir(
        root,
        layout,
        &sequences,
        Some("is --root the folder that contains sequences/?".into()),
    )?;
    let seq_dir = sequences.join(&id);
    let available = list_dirs(&sequences).join(", ");
    require_dir(
        root,
        layout,
        &seq_dir,
        Some(format!("unknown sequence '{id}'; found: {available}")),
    )?;
    let scan_dir = seq_dir.join("velodyne");
    let image_dir = seq_dir.join("image_2");
    require_dir(root, layout, &scan_dir, None)?;
    require_dir(root, layout, &image_dir, None)?;
    let (paired, unpaired) = pair(
        numbered_files(&scan_dir, "bin")?,
        numbered_files(&image_dir, "png")?,
        &image_dir,
        &scan_dir,
    );
    // Frame numbers index times.txt and the pose file; on disk (scans and images together)
    // they run 0..N-1 without gaps.
    let mut on_disk: Vec<(u64, &Path)> = paired.iter().map(|(n, p, _)| (*n, p.as_path())).collect();
    on_disk.extend(
        unpaired
            .scans_without_image
            .iter()
            .map(|(n, p)| (*n, p.as_path())),
    );
    on_disk.extend(
        unpaired
            .images_without_scan
            .iter()
            .map(|(n, p)| (*n, p.as_path())),
    );
    on_disk.sort_unstable();
    on_disk.dedup_by_key(|(n, _)| *n);
    if let Some((pos, (n, p))) = on_disk
        .iter()
        .enumerate()
        .find(|(pos, (n, _))| *n != *pos as u64)
    {
        return Err(Error::invalid_frame(
            p,
            *n,
            format!("KITTI odometry frames are numbered 0..N-1 without gaps; expected frame {pos}"),
        ));
    }
    let count = on_disk.len();

    let times_path = seq_dir.join("times.txt");
    let times = if times_path.is_file() {
        let t = timestamps::read_seconds(&times_path)?;
        if t.len() != count {
            return Err(Error::invalid(
                &times_path,
                format!("{} lines, but the sequence has {count} frames", t.len()),
            ));
        }
        t
    } else {
        // KITTI records at 10 Hz.
        (0..count as u64).map(|i| i * 100_000_000).collect()
    };

    let pose_path = match kind {
        DatasetKind::SemanticKitti => seq_dir.join("poses.txt"),
        _ => root.join("poses").join(format!("{id}.txt")),
    };
    // Sequences 11-21 have no public poses: frames are kept without pose.
    let poses = if pose_path.is_file() {
        poses::read_kitti_poses(&pose_path, count)?
            .into_iter()
            .map(Some)
            .collect()
    } else {
        vec![None; count]
    };

    let calib_path = seq_dir.join("calib.txt");
    let calibration = calib_path
        .is_file()
        .then(|| CalibrationFile {
            name: "calib.txt".into(),
            path: calib_path,
        })
        .into_iter()
        .collect();

    let frames = paired
        .into_iter()
        .map(|(index, scan_path, image_path)| FrameSource {
            index,
            scan_path,
            image_path,
            right_image_path: None,
            timestamp_ns: times[index as usize],
            pose: poses[index as usize],
        })
        .collect();
    Ok(Sequence {
        kind,
        root: root.to_path_buf(),
        id,
        frames,
        calibration,
        ground_axes: [0, 2],
        unpaired,
        fisheye_gaps: None,
        pose_frame: "camera 0 (x right, y down, z forward) in the first camera-0 frame".into(),
    })
}
