//! KITTI raw: `<date>/<date>_drive_<NNNN>_sync/{velodyne_points,image_02,oxts}/data`,
//! calibration `<date>/calib_*.txt`. Poses from OXTS, as the KITTI devkit computes them;
//! a frame without an OXTS record is kept without pose.

use crate::files::{list_dirs, numbered_files, pair, require_dir};
use crate::{poses, timestamps, CalibrationFile, DatasetKind, FrameSource, Sequence};
use liploc_core::{Error, Result};
use std::path::Path;

pub(crate) fn open(root: &Path, sequence: &str) -> Result<Sequence> {
    let layout = "kitti-raw";
    let drive = if sequence.ends_with("_sync") {
        sequence.to_string()
    } else {
        format!("{sequence}_sync")
    };
    if drive.len() < 10 || !drive.contains("_drive_") {
        return Err(Error::Usage(format!(
            "kitti-raw sequence '{sequence}' is not a drive name like 2011_09_26_drive_0001"
        )));
    }
    let date = &drive[..10];
    let date_dir = root.join(date);
    require_dir(
        root,
        layout,
        &date_dir,
        Some("is --root the folder that contains the date folders?".into()),
    )?;
    let drive_dir = date_dir.join(&drive);
    let available = list_dirs(&date_dir).join(", ");
    require_dir(
        root,
        layout,
        &drive_dir,
        Some(format!("unknown drive; found: {available}")),
    )?;
    let scan_dir = drive_dir.join("velodyne_points/data");
    let image_dir = drive_dir.join("image_02/data");
    let oxts_dir = drive_dir.join("oxts/data");
    for d in [&scan_dir, &image_dir, &oxts_dir] {
        require_dir(root, layout, d, None)?;
    }
    let (paired, unpaired) = pair(
        numbered_files(&scan_dir, "bin")?,
        numbered_files(&image_dir, "png")?,
        &image_dir,
        &scan_dir,
    );

    // OXTS records that exist, in frame order; the devkit's origin is the first of them.
    let oxts_files = numbered_files(&oxts_dir, "txt")?;
    let mut with_oxts = Vec::new();
    let mut records = Vec::new();
    for (n, path) in &oxts_files {
        records.push(poses::read_oxts(path).map_err(|e| e.with_frame(*n))?);
        with_oxts.push(*n);
    }
    let pose_of: std::collections::BTreeMap<u64, _> = with_oxts
        .into_iter()
        .zip(poses::oxts_to_poses(&records))
        .collect();

    let times_path = drive_dir.join("velodyne_points/timestamps.txt");
    let times = timestamps::read_datetimes(&times_path)?;
    let mut frames = Vec::with_capacity(paired.len());
    for (index, scan_path, image_path) in paired {
        let timestamp_ns = *times.get(index as usize).ok_or_else(|| {
            Error::invalid_frame(&times_path, index, "no timestamp line for this frame")
        })?;
        frames.push(FrameSource {
            index,
            scan_path,
            image_path,
            right_image_path: None,
            timestamp_ns,
            pose: pose_of.get(&index).copied(),
        });
    }
    let calibration = [
        "calib_cam_to_cam.txt",
        "calib_velo_to_cam.txt",
        "calib_imu_to_velo.txt",
    ]
    .iter()
    .map(|name| CalibrationFile {
        name: (*name).into(),
        path: date_dir.join(name),
    })
    .filter(|c| c.path.is_file())
    .collect();
    Ok(Sequence {
        kind: DatasetKind::KittiRaw,
        root: root.to_path_buf(),
        id: drive,
        frames,
        calibration,
        ground_axes: [0, 1],
        unpaired,
        fisheye_gaps: None,
        pose_frame:
            "IMU (x forward, y left, z up) relative to the first OXTS record (KITTI devkit)".into(),
    })
}
