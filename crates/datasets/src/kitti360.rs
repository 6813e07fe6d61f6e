//! KITTI-360: `data_3d_raw/<drive>/velodyne_points/data/*.bin`,
//! `data_2d_raw/<drive>/image_00/data_rect/*.png`, `data_poses/<drive>/poses.txt`
//! (frame number + 3x4 IMU pose in the world frame), `calibration/*.txt`.
//! Frame numbers need not start at 0 or be contiguous; frames without a pose are kept.
//! [`open_fisheye`] reads the two fisheye cameras instead of `image_00`.

use crate::files::{list_dirs, numbered_files, pair, require_dir};
use crate::{
    poses, timestamps, CalibrationFile, DatasetKind, FisheyeGaps, FrameSource, MissingFisheye,
    Sequence, Unpaired,
};
use liploc_core::{Error, Result};
use std::path::{Path, PathBuf};

/// `0`, `0000`, `2013_05_28_drive_0000_sync` -> `2013_05_28_drive_0000_sync`.
pub fn drive_name(sequence: &str) -> String {
    if let Ok(n) = sequence.parse::<u32>() {
        return format!("2013_05_28_drive_{n:04}_sync");
    }
    if sequence.ends_with("_sync") {
        sequence.to_string()
    } else {
        format!("{sequence}_sync")
    }
}

/// The drive's folder in `data_3d_raw`, checked, with a hint listing the drives there.
fn drive_dir(root: &Path, drive: &str, sequence: &str) -> Result<std::path::PathBuf> {
    let raw3d = root.join("data_3d_raw");
    require_dir(
        root,
        LAYOUT,
        &raw3d,
        Some("is --root the KITTI-360 folder that contains data_3d_raw/?".into()),
    )?;
    let available = list_dirs(&raw3d).join(", ");
    let drive3d = raw3d.join(drive);
    require_dir(
        root,
        LAYOUT,
        &drive3d,
        Some(format!("unknown sequence '{sequence}'; found: {available}")),
    )?;
    Ok(drive3d)
}

const LAYOUT: &str = "kitti360";

pub(crate) fn open(root: &Path, sequence: &str) -> Result<Sequence> {
    let drive = drive_name(sequence);
    let drive3d = drive_dir(root, &drive, sequence)?;
    let scan_dir = drive3d.join("velodyne_points/data");
    let image_dir = root
        .join("data_2d_raw")
        .join(&drive)
        .join("image_00/data_rect");
    require_dir(root, LAYOUT, &scan_dir, None)?;
    require_dir(root, LAYOUT, &image_dir, None)?;
    let (paired, unpaired) = pair(
        numbered_files(&scan_dir, "bin")?,
        numbered_files(&image_dir, "png")?,
        &image_dir,
        &scan_dir,
    );
    let frames = paired
        .into_iter()
        .map(|(index, scan, image)| (index, scan, image, None))
        .collect();
    assemble(
        root,
        drive,
        &drive3d,
        frames,
        unpaired,
        None,
        &PERSPECTIVE_CALIBRATION,
    )
}

const PERSPECTIVE_CALIBRATION: [&str; 3] = [
    "perspective.txt",
    "calib_cam_to_velo.txt",
    "calib_cam_to_pose.txt",
];

/// The two fisheye cameras' folders under `data_2d_raw/<drive>/`.
pub const FISHEYE_CAMERAS: [&str; 2] = ["image_02", "image_03"];

/// A KITTI-360 drive with its two fisheye cameras as the camera:
/// `data_2d_raw/<drive>/image_02/data_rgb/*.png` (left) and `image_03/data_rgb/*.png`
/// (right) beside the scans. A scan that misses either image is dropped, or with
/// [`MissingFisheye::Previous`] takes that camera's image of the frame before; both are
/// counted in [`Sequence::fisheye_gaps`]. Fisheye images without a scan are in
/// [`Sequence::unpaired`]. The cameras' calibration files (`image_02.yaml`,
/// `image_03.yaml`) are listed when present.
pub fn open_fisheye(root: &Path, sequence: &str, missing: MissingFisheye) -> Result<Sequence> {
    crate::require_root(DatasetKind::Kitti360, root)?;
    let drive = drive_name(sequence);
    let drive3d = drive_dir(root, &drive, sequence)?;
    let scan_dir = drive3d.join("velodyne_points/data");
    require_dir(root, LAYOUT, &scan_dir, None)?;
    let dirs = FISHEYE_CAMERAS.map(|c| {
        root.join("data_2d_raw")
            .join(&drive)
            .join(c)
            .join("data_rgb")
    });
    for d in &dirs {
        require_dir(
            root,
            LAYOUT,
            d,
            Some("the fisheye images (KITTI-360's data_2d_raw image_02 and image_03)".into()),
        )?;
    }
    let scans = numbered_files(&scan_dir, "bin")?;
    let [left, right] = [
        numbered_files(&dirs[0], "png")?,
        numbered_files(&dirs[1], "png")?,
    ];
    let mut gaps = FisheyeGaps::default();
    let mut frames = Vec::with_capacity(scans.len());
    for (&n, scan) in &scans {
        // Each camera's image of frame n: its own, or with `Previous` frame n-1's (filled).
        let pick = |images: &std::collections::BTreeMap<u64, PathBuf>| match images.get(&n) {
            Some(p) => Some((p.clone(), false)),
            None if missing == MissingFisheye::Previous => n
                .checked_sub(1)
                .and_then(|m| images.get(&m))
                .map(|p| (p.clone(), true)),
            None => None,
        };
        match [pick(&left), pick(&right)] {
            [Some((l, l_filled)), Some((r, r_filled))] => {
                for (camera, filled) in FISHEYE_CAMERAS.iter().zip([l_filled, r_filled]) {
                    if filled {
                        gaps.filled_from_previous.push((n, camera.to_string()));
                    }
                }
                frames.push((n, scan.clone(), l, Some(r)));
            }
            picked => {
                let cameras = FISHEYE_CAMERAS
                    .iter()
                    .zip(&picked)
                    .filter(|(_, p)| p.is_none())
                    .map(|(c, _)| c.to_string())
                    .collect();
                gaps.dropped.push((n, cameras));
            }
        }
    }
    let mut unpaired = Unpaired {
        image_dir: dirs[0].clone(),
        scan_dir: scan_dir.clone(),
        ..Unpaired::default()
    };
    let mut without_scan: Vec<(u64, PathBuf)> = left
        .into_iter()
        .chain(right)
        .filter(|(n, _)| !scans.contains_key(n))
        .collect();
    without_scan.sort();
    without_scan.dedup_by_key(|(n, _)| *n);
    unpaired.images_without_scan = without_scan;
    assemble(
        root,
        drive,
        &drive3d,
        frames,
        unpaired,
        Some(gaps),
        &FISHEYE_CALIBRATION,
    )
}

const FISHEYE_CALIBRATION: [&str; 5] = [
    "image_02.yaml",
    "image_03.yaml",
    "perspective.txt",
    "calib_cam_to_velo.txt",
    "calib_cam_to_pose.txt",
];

/// The rest of a sequence: poses, timestamps, calibration files.
fn assemble(
    root: &Path,
    drive: String,
    drive3d: &Path,
    paired: Vec<(u64, PathBuf, PathBuf, Option<PathBuf>)>,
    unpaired: Unpaired,
    fisheye_gaps: Option<FisheyeGaps>,
    calibration: &[&str],
) -> Result<Sequence> {
    let pose_path = root.join("data_poses").join(&drive).join("poses.txt");
    if !pose_path.is_file() {
        return Err(Error::Layout {
            root: root.to_path_buf(),
            layout: LAYOUT.into(),
            missing: format!("data_poses/{drive}/poses.txt"),
            hint: None,
        });
    }
    let poses = poses::read_kitti360_poses(&pose_path)?;

    // timestamps.txt has one line per frame number, starting at frame 0.
    let times_path = drive3d.join("velodyne_points/timestamps.txt");
    let times = if times_path.is_file() {
        Some(timestamps::read_datetimes(&times_path)?)
    } else {
        None
    };
    let mut frames = Vec::with_capacity(paired.len());
    for (index, scan_path, image_path, right_image_path) in paired {
        let timestamp_ns = match &times {
            Some(t) => *t.get(index as usize).ok_or_else(|| {
                Error::invalid_frame(&times_path, index, "no timestamp line for this frame")
            })?,
            None => index * 100_000_000,
        };
        frames.push(FrameSource {
            index,
            scan_path,
            image_path,
            right_image_path,
            timestamp_ns,
            pose: poses.get(&index).copied(),
        });
    }
    let calibration = calibration
        .iter()
        .map(|name| CalibrationFile {
            name: (*name).into(),
            path: root.join("calibration").join(name),
        })
        .filter(|c| c.path.is_file())
        .collect();
    Ok(Sequence {
        kind: DatasetKind::Kitti360,
        root: root.to_path_buf(),
        id: drive,
        frames,
        calibration,
        ground_axes: [0, 1],
        unpaired,
        fisheye_gaps,
        pose_frame: "IMU/GPS (x forward, y left, z up) in the KITTI-360 world frame".into(),
    })
}
