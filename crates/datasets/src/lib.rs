//! liploc-datasets: readers for the on-disk layouts of KITTI odometry, SemanticKITTI,
//! KITTI-360 and KITTI raw (and so for the synthetic world, which writes the same
//! layouts). A reader lists a sequence's frames (scan file, image file, timestamp, pose)
//! and checks the layout up front; [`read_scan`] and [`read_image`] load one frame.
//!
//! Poses keep each dataset's own convention, recorded in [`Sequence::pose_frame`], with the
//! two ground-plane axes in [`Sequence::ground_axes`]:
//! - KITTI odometry / SemanticKITTI: camera 0 in the first camera-0 frame (ground x, z).
//! - KITTI-360: IMU/GPS in the world frame of `data_poses` (ground x, y).
//! - KITTI raw: IMU from OXTS, relative to the first OXTS frame, as the KITTI devkit
//!   computes it (Mercator scale from the first frame's latitude; ground x, y).
//!
//! ```no_run
//! use liploc_datasets::{open_sequence, DatasetKind};
//! let seq = open_sequence(DatasetKind::Kitti, "/data/kitti".as_ref(), "08").unwrap();
//! println!("{} frames, {} without pose", seq.frames.len(), seq.frames_without_pose());
//! ```

pub mod calib;
mod files;
mod kitti;
mod kitti360;
mod kitti_raw;
pub mod poses;
pub mod preprocessing;
mod scan;
pub mod timestamps;

pub use kitti::sequence_name as kitti_sequence_name;
pub use kitti360::{drive_name as kitti360_drive_name, open_fisheye, FISHEYE_CAMERAS};
pub use scan::{
    decode_image, decode_image_as, parse_scan, read_image, read_image_size, read_scan, Scan,
};

use liploc_core::names::Named;
use liploc_core::{Error, Pose, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DatasetKind {
    Kitti,
    #[serde(rename = "semantickitti")]
    SemanticKitti,
    #[serde(rename = "kitti360")]
    Kitti360,
    KittiRaw,
    /// A robot's recording (ROS 2 MCAP bag), read by liploc-preprocess through
    /// liploc-rosbag rather than listed as files here.
    Rosbag,
}

liploc_core::named!(
    DatasetKind,
    "dataset",
    Kitti => "kitti": "KITTI odometry: sequences/XX + poses/XX.txt",
    SemanticKitti => "semantickitti": "SemanticKITTI: poses in sequences/XX/poses.txt",
    Kitti360 => "kitti360": "KITTI-360: data_3d_raw, data_2d_raw, data_poses",
    KittiRaw => "kitti-raw": "KITTI raw: <date>/<date>_drive_NNNN_sync with OXTS poses",
    Rosbag => "rosbag": "a ROS 2 (MCAP) or ROS 1 bag given by --bag",
);

/// One frame of a sequence on disk, before loading.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSource {
    /// The dataset's frame number (file stem).
    pub index: u64,
    pub scan_path: PathBuf,
    /// The camera image (KITTI-360 fisheye: the left camera's, `image_02`).
    pub image_path: PathBuf,
    /// KITTI-360 fisheye only: the right camera's image (`image_03`).
    pub right_image_path: Option<PathBuf>,
    pub timestamp_ns: u64,
    /// `None` for a frame the dataset gives no pose for.
    pub pose: Option<Pose>,
}

/// A calibration file that travels with the preprocessed frames.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationFile {
    pub name: String,
    pub path: PathBuf,
}

/// Files that had no partner: a scan without its camera image, or the reverse. They are
/// not frames of the sequence; [`Unpaired::strict_error`] is the refusal of `--strict`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Unpaired {
    pub scans_without_image: Vec<(u64, PathBuf)>,
    pub images_without_scan: Vec<(u64, PathBuf)>,
    pub scan_dir: PathBuf,
    pub image_dir: PathBuf,
}

impl Unpaired {
    pub fn is_empty(&self) -> bool {
        self.scans_without_image.is_empty() && self.images_without_scan.is_empty()
    }

    /// An error naming the first unpaired file, when there is one.
    pub fn strict_error(&self) -> Option<Error> {
        if let Some((n, p)) = self.scans_without_image.first() {
            return Some(Error::invalid_frame(
                p,
                *n,
                format!(
                    "scan has no camera image in {} (--strict; without it such frames are dropped and counted)",
                    self.image_dir.display()
                ),
            ));
        }
        self.images_without_scan.first().map(|(n, p)| {
            Error::invalid_frame(
                p,
                *n,
                format!(
                    "camera image has no scan in {} (--strict; without it such frames are dropped and counted)",
                    self.scan_dir.display()
                ),
            )
        })
    }

    /// One line for a user: how many of each, and the first frame numbers.
    pub fn summary(&self) -> String {
        let list = |v: &[(u64, PathBuf)]| {
            let mut s: Vec<String> = v.iter().take(5).map(|(n, _)| n.to_string()).collect();
            if v.len() > 5 {
                s.push("...".into());
            }
            s.join(", ")
        };
        format!(
            "{} scans without a camera image (frames {}), {} camera images without a scan (frames {})",
            self.scans_without_image.len(),
            list(&self.scans_without_image),
            self.images_without_scan.len(),
            list(&self.images_without_scan)
        )
    }
}

#[derive(Debug, Clone)]
pub struct Sequence {
    pub kind: DatasetKind,
    pub root: PathBuf,
    /// Normalised sequence name (`08`, `2013_05_28_drive_0000_sync`, `2011_09_26_drive_0001_sync`).
    pub id: String,
    pub frames: Vec<FrameSource>,
    pub calibration: Vec<CalibrationFile>,
    pub ground_axes: [usize; 2],
    pub pose_frame: String,
    /// Scans and images that were left out because their partner is missing.
    pub unpaired: Unpaired,
    /// KITTI-360 fisheye only: frames missing a fisheye image, dropped or filled.
    pub fisheye_gaps: Option<FisheyeGaps>,
}

/// Which camera a frame's camera image comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CameraInput {
    /// The dataset's perspective camera (KITTI `image_2`, KITTI-360 `image_00`).
    #[default]
    Perspective,
    /// KITTI-360's fisheye pair mapped as the authors' release maps it (ideal
    /// equidistant lens, no calibration), left camera first.
    FisheyeRelease,
    /// KITTI-360's fisheye pair through each camera's MEI calibration
    /// (`calibration/image_02.yaml`, `image_03.yaml`), left camera first.
    FisheyeCalibrated,
}

liploc_core::named!(
    CameraInput,
    "camera",
    Perspective => "perspective": "the front perspective camera (KITTI image_2, KITTI-360 image_00)",
    FisheyeRelease => "fisheye-release": "KITTI-360's two fisheye cameras side by side as the release maps them (ideal equidistant lens)",
    FisheyeCalibrated => "fisheye-calibrated": "the two fisheye cameras through their own MEI calibrations (true equirectangular)",
);

impl CameraInput {
    pub fn is_fisheye(self) -> bool {
        self != CameraInput::Perspective
    }
}

/// What to do with a scan whose fisheye image (left or right) is missing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MissingFisheye {
    /// Leave the frame out (counted).
    Drop,
    /// Take that camera's image of the frame before (counted), as the authors' release
    /// does; when that one is missing too, the frame is left out.
    Previous,
}

liploc_core::named!(
    MissingFisheye,
    "choice for a missing fisheye image",
    Drop => "drop": "drop the frame (counted)",
    Previous => "previous": "take the frame before's image, as the release does (counted)",
);

/// Frames of a fisheye sequence that missed an image of one or both cameras.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct FisheyeGaps {
    /// Left out: the frame, and the camera folders without its image.
    pub dropped: Vec<(u64, Vec<String>)>,
    /// Given the frame before's image: the frame, and the camera folder.
    pub filled_from_previous: Vec<(u64, String)>,
}

impl FisheyeGaps {
    pub fn is_empty(&self) -> bool {
        self.dropped.is_empty() && self.filled_from_previous.is_empty()
    }

    /// One line for a user: how many of each (those there are), and the first frames.
    pub fn summary(&self) -> String {
        let first = |v: Vec<String>| {
            let more = if v.len() > 5 { ", ..." } else { "" };
            v.into_iter().take(5).collect::<Vec<_>>().join(", ") + more
        };
        let mut parts = Vec::new();
        if !self.dropped.is_empty() {
            parts.push(format!(
                "{} frames dropped for a missing fisheye image ({})",
                self.dropped.len(),
                first(
                    self.dropped
                        .iter()
                        .map(|(n, c)| format!("{n}: {}", c.join("+")))
                        .collect()
                )
            ));
        }
        if !self.filled_from_previous.is_empty() {
            parts.push(format!(
                "{} fisheye images taken from the frame before ({})",
                self.filled_from_previous.len(),
                first(
                    self.filled_from_previous
                        .iter()
                        .map(|(n, c)| format!("{n}: {c}"))
                        .collect()
                )
            ));
        }
        if parts.is_empty() {
            "no fisheye image missing".into()
        } else {
            parts.join(", ")
        }
    }
}

impl Sequence {
    pub fn frames_without_pose(&self) -> usize {
        self.frames.iter().filter(|f| f.pose.is_none()).count()
    }
}

/// A dataset root that is not a directory is a layout error.
fn require_root(kind: DatasetKind, root: &Path) -> Result<()> {
    if root.is_dir() {
        return Ok(());
    }
    Err(Error::Layout {
        root: root.to_path_buf(),
        layout: kind.name().into(),
        missing: "the directory itself".into(),
        hint: None,
    })
}

/// Open one sequence of a dataset, checking its layout and listing its frames.
pub fn open_sequence(kind: DatasetKind, root: &Path, sequence: &str) -> Result<Sequence> {
    require_root(kind, root)?;
    match kind {
        DatasetKind::Kitti | DatasetKind::SemanticKitti => kitti::open(kind, root, sequence),
        DatasetKind::Kitti360 => kitti360::open(root, sequence),
        DatasetKind::KittiRaw => kitti_raw::open(root, sequence),
        DatasetKind::Rosbag => Err(Error::Usage(
            "a ROS bag is not a folder of files: liploc-preprocess --dataset rosbag --bag PATH reads it".into(),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closed_sets_are_named_once() {
        liploc_core::names::assert_names_round_trip::<DatasetKind>();
        liploc_core::names::assert_names_round_trip::<MissingFisheye>();
        liploc_core::names::assert_names_round_trip::<CameraInput>();
    }

    #[test]
    fn fisheye_gaps_summary_names_what_there_is() {
        let mut g = FisheyeGaps::default();
        assert_eq!(g.summary(), "no fisheye image missing");
        g.dropped = (1..=7)
            .map(|n| (n, vec!["image_02".to_string(), "image_03".into()]))
            .collect();
        assert_eq!(
            g.summary(),
            "7 frames dropped for a missing fisheye image (1: image_02+image_03, 2: image_02+image_03, \
             3: image_02+image_03, 4: image_02+image_03, 5: image_02+image_03, ...)"
        );
        g.dropped.clear();
        g.filled_from_previous = vec![(9, "image_03".into())];
        assert_eq!(
            g.summary(),
            "1 fisheye images taken from the frame before (9: image_03)"
        );
    }
}
