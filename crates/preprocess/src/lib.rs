//! liploc-preprocess as a library: one dataset sequence -> one frames MCAP
//! (`liploc.frames/1`). Each frame's scan becomes the release's cropped range image
//! (liploc-lidar), its camera image is resized to the model input, and its pose is
//! carried over. Frames are processed in parallel batches and written in order.
//!
//! The camera image is the dataset's perspective image, or for KITTI-360 the two fisheye
//! images as one side-by-side equirectangular pair ([`CameraInput`], liploc-fisheye).

use liploc_core::frames::{Frame, FramesMeta, FramesWriter, RgbImage};
use liploc_core::names::Named;
use liploc_core::provenance::{hash_bytes, hash_file, CombinedHash, Provenance};
use liploc_core::{Error, Result};
pub use liploc_datasets::preprocessing::PreprocessParams;
pub use liploc_datasets::CameraInput;
use liploc_datasets::{decode_image, parse_scan, FrameSource, Sequence};
use liploc_fisheye::{MeiCalibration, PairMapper};
use liploc_io::error::read_file;
use liploc_lidar::project;
use liploc_resize::resize_rgb8;
pub use liploc_resize::CameraResize;
use rayon::prelude::*;
use serde::Serialize;
use std::path::{Path, PathBuf};

pub mod rosbag;

pub const TOOL: &str = "liploc-preprocess";

/// Which frames of the sequence to convert.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Selection {
    /// Half-open range of frame numbers.
    pub frames: Option<(u64, u64)>,
    /// `(I, N)`: frames whose number mod N == I.
    pub shard: Option<(u32, u32)>,
}

impl Selection {
    pub fn apply<'a>(&self, seq: &'a Sequence) -> Vec<&'a FrameSource> {
        seq.frames
            .iter()
            .filter(|f| self.frames.is_none_or(|(a, b)| f.index >= a && f.index < b))
            .filter(|f| {
                self.shard
                    .is_none_or(|(i, n)| f.index % u64::from(n) == u64::from(i))
            })
            .collect()
    }
}

/// Per-frame counts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct FrameStats {
    pub points: u64,
    pub non_finite_dropped: u64,
    pub valid_pixels: u64,
    pub pixels: u64,
}

impl std::ops::AddAssign for FrameStats {
    fn add_assign(&mut self, o: Self) {
        self.points += o.points;
        self.non_finite_dropped += o.non_finite_dropped;
        self.valid_pixels += o.valid_pixels;
        self.pixels += o.pixels;
    }
}

pub fn resize_rgb(img: &RgbImage, width: u32, height: u32, how: CameraResize) -> RgbImage {
    RgbImage {
        width,
        height,
        data: resize_rgb8(&img.data, img.width, img.height, width, height, how),
    }
}

/// How a sequence's camera images are read: the size every image must have (taken from
/// the first frame's), and for fisheye input the two cameras' maps, made once.
pub struct CameraSetup {
    /// `(width, height, frame)` of the first frame's image(s): left, and right for fisheye.
    pub sizes: Vec<(u32, u32, u64)>,
    pub fisheye: Option<PairMapper>,
}

impl CameraSetup {
    /// For the first selected frame of `seq`; calibrated fisheye input reads and checks
    /// the two calibration files.
    pub fn new(seq: &Sequence, first: &FrameSource, camera: CameraInput) -> Result<Self> {
        let mut paths = vec![first.image_path.clone()];
        if camera.is_fisheye() {
            paths.push(first.right_image_path.clone().ok_or_else(|| {
                Error::Usage(format!(
                    "{} {} was not opened with its fisheye images",
                    seq.kind.name(),
                    seq.id
                ))
            })?);
        }
        let mut sizes = Vec::new();
        for p in &paths {
            let (w, h) =
                liploc_datasets::read_image_size(p).map_err(|e| e.with_frame(first.index))?;
            sizes.push((w, h, first.index));
        }
        let fisheye = match camera {
            CameraInput::Perspective => None,
            CameraInput::FisheyeRelease => Some(PairMapper::release(sizes[0].0, sizes[1].0)),
            CameraInput::FisheyeCalibrated => {
                let [left, right] =
                    liploc_datasets::FISHEYE_CAMERAS.map(|c| calibration_of(seq, c));
                let (left, right) = (left?, right?);
                for ((cal, path), &(w, h, _)) in [&left, &right].into_iter().zip(&sizes) {
                    if (cal.width, cal.height) != (w, h) {
                        return Err(Error::invalid(
                            path,
                            format!(
                                "calibrates a {}x{} image but the fisheye images are {w}x{h} (frame {})",
                                cal.width, cal.height, first.index
                            ),
                        ));
                    }
                }
                Some(PairMapper::calibrated(&left.0, &right.0))
            }
        };
        Ok(Self { sizes, fisheye })
    }
}

/// A fisheye camera's MEI calibration from the sequence's `calibration/<camera>.yaml`.
fn calibration_of(seq: &Sequence, camera: &str) -> Result<(MeiCalibration, PathBuf)> {
    let name = format!("{camera}.yaml");
    let file = seq.calibration.iter().find(|c| c.name == name).ok_or_else(|| Error::Layout {
        root: seq.root.clone(),
        layout: seq.kind.name().into(),
        missing: format!("calibration/{name}"),
        hint: Some("--camera fisheye-calibrated needs KITTI-360's fisheye calibration (calibration/image_02.yaml and image_03.yaml); --camera fisheye-release needs none".into()),
    })?;
    Ok((MeiCalibration::read(&file.path)?, file.path.clone()))
}

/// Read and decode one camera image, checking its size against the sequence's first.
fn read_camera(path: &Path, index: u64, first: (u32, u32, u64)) -> Result<(RgbImage, Vec<u8>)> {
    let bytes = read_file(path)?;
    let img = decode_image(path, &bytes).map_err(|e| e.with_frame(index))?;
    let (w, h, first) = first;
    if (img.width, img.height) != (w, h) {
        return Err(Error::invalid_frame(
            path,
            index,
            format!(
                "camera image is {}x{} but the sequence's first (frame {first}) is {w}x{h}",
                img.width, img.height
            ),
        ));
    }
    Ok((img, bytes))
}

/// An input file and the blake3 hash of its content.
pub type InputHash = (PathBuf, String);

/// One frame from its files; also returns each input file with its content hash.
pub fn process_frame(
    src: &FrameSource,
    params: &PreprocessParams,
    setup: &CameraSetup,
) -> Result<(Frame, FrameStats, Vec<InputHash>)> {
    let scan_bytes = read_file(&src.scan_path)?;
    let scan = parse_scan(&src.scan_path, &scan_bytes).map_err(|e| e.with_frame(src.index))?;
    let mut hashes = vec![(src.scan_path.clone(), hash_bytes(&scan_bytes))];
    let (camera, image_bytes) = read_camera(&src.image_path, src.index, setup.sizes[0])?;
    hashes.push((src.image_path.clone(), hash_bytes(&image_bytes)));
    let camera = match (&setup.fisheye, &src.right_image_path) {
        (None, _) => camera,
        (Some(mapper), Some(right_path)) => {
            let (right, right_bytes) = read_camera(right_path, src.index, setup.sizes[1])?;
            hashes.push((right_path.clone(), hash_bytes(&right_bytes)));
            let (data, width, height) = mapper.pair(
                (&camera.data, camera.width, camera.height),
                (&right.data, right.width, right.height),
            );
            RgbImage {
                width,
                height,
                data,
            }
        }
        (Some(_), None) => {
            return Err(Error::invalid_frame(
                &src.image_path,
                src.index,
                "no right fisheye image",
            ))
        }
    };
    let range = project(&scan.points, &params.projection);
    let stats = FrameStats {
        points: scan.points.len() as u64 + scan.non_finite_dropped as u64,
        non_finite_dropped: scan.non_finite_dropped as u64,
        valid_pixels: range.range_m.iter().filter(|&&r| r > 0.0).count() as u64,
        pixels: range.range_m.len() as u64,
    };
    let frame = Frame {
        index: src.index,
        timestamp_ns: src.timestamp_ns,
        range,
        camera: resize_rgb(
            &camera,
            params.camera_width,
            params.camera_height,
            params.camera_resize,
        ),
        pose: src.pose,
    };
    Ok((frame, stats, hashes))
}

pub struct Outcome {
    pub meta: FramesMeta,
    pub stats: FrameStats,
}

/// Convert the selected frames of `seq` into `out` (atomically). `progress` is called
/// with the number of frames finished so far.
pub fn run(
    seq: &Sequence,
    params: &PreprocessParams,
    selection: &Selection,
    out: &Path,
    mut progress: impl FnMut(usize),
) -> Result<Outcome> {
    params
        .projection
        .validate()
        .map_err(|m| Error::Usage(format!("bad projection parameters: {m}")))?;
    let frames = selection.apply(seq);
    if frames.is_empty() {
        return Err(Error::Usage(format!(
            "no frames selected from {} sequence {} ({} frames on disk)",
            seq.kind.name(),
            seq.id,
            seq.frames.len()
        )));
    }
    if params.camera.is_fisheye() != seq.fisheye_gaps.is_some() {
        return Err(Error::Usage(format!(
            "--camera {} needs the sequence opened {}",
            params.camera.name(),
            if params.camera.is_fisheye() {
                "with its fisheye images (liploc_datasets::open_fisheye)"
            } else {
                "with its perspective camera"
            }
        )));
    }
    // Before the output is created: a bad calibration or first image writes nothing.
    let setup = CameraSetup::new(seq, frames[0], params.camera)?;
    let mut writer = FramesWriter::create(out)?;
    let mut provenance = Provenance::new(
        TOOL,
        env!("CARGO_PKG_VERSION"),
        serde_json::json!({
            "preprocessing": params.to_json(),
            "frames": selection.frames,
            "shard": selection.shard,
            // Files left out because their partner is missing (frame numbers).
            "unpaired": {
                "scans_without_image": seq.unpaired.scans_without_image.iter().map(|(n, _)| n).collect::<Vec<_>>(),
                "images_without_scan": seq.unpaired.images_without_scan.iter().map(|(n, _)| n).collect::<Vec<_>>(),
            },
            // Fisheye input: frames left out for a missing image, and images taken from
            // the frame before (frame number, camera).
            "fisheye_gaps": seq.fisheye_gaps,
        }),
    );
    for c in &seq.calibration {
        if c.name.ends_with(".yaml") {
            MeiCalibration::read(&c.path)?;
        } else {
            liploc_datasets::calib::check_numeric(&c.path)?;
        }
        let data = read_file(&c.path)?;
        writer.attach(&c.name, "text/plain", &data)?;
        provenance.inputs.push(liploc_core::provenance::InputHash {
            path: c.path.display().to_string(),
            blake3: hash_file(&c.path)?,
        });
    }
    let mut combined = CombinedHash::default();
    let mut total = FrameStats::default();
    // Batches keep memory bounded while every core works; order is kept for the writer.
    let batch = (rayon::current_num_threads() * 8).max(8);
    let mut done = 0;
    for chunk in frames.chunks(batch) {
        let results: Vec<Result<_>> = chunk
            .par_iter()
            .map(|f| process_frame(f, params, &setup))
            .collect();
        for (src, result) in chunk.iter().zip(results) {
            let (frame, stats, hashes) = result?;
            debug_assert_eq!(frame.index, src.index);
            for (path, hash) in hashes {
                combined.add(&path.display().to_string(), &hash);
            }
            writer.write_frame(&frame)?;
            total += stats;
        }
        done += chunk.len();
        progress(done);
    }
    provenance.inputs.push(liploc_core::provenance::InputHash {
        path: format!(
            "{} sequence {} ({} scans + images)",
            seq.kind.name(),
            seq.id,
            frames.len()
        ),
        blake3: combined.finish(),
    });
    let meta = FramesMeta {
        format: String::new(),
        dataset: seq.kind.name().to_string(),
        sequence: seq.id.clone(),
        source_root: seq.root.display().to_string(),
        frame_count: 0,
        frames_without_pose: 0,
        frame_indices: Vec::new(),
        timestamps_ns: Vec::new(),
        preprocessing: params.to_json(),
        ground_axes: seq.ground_axes,
        pose_frame: seq.pose_frame.clone(),
        shard: selection.shard.map(|(i, n)| [i, n]),
        stats: {
            let mut stats = serde_json::to_value(total).expect("stats serialise");
            stats["scans_without_image"] = seq.unpaired.scans_without_image.len().into();
            stats["images_without_scan"] = seq.unpaired.images_without_scan.len().into();
            if let Some(g) = &seq.fisheye_gaps {
                stats["fisheye_frames_dropped"] = g.dropped.len().into();
                stats["fisheye_images_from_previous"] = g.filled_from_previous.len().into();
            }
            stats
        },
        provenance,
    };
    let meta = writer.finish(meta)?;
    Ok(Outcome { meta, stats: total })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_names_are_the_recorded_ones() {
        for c in [
            CameraInput::Perspective,
            CameraInput::FisheyeRelease,
            CameraInput::FisheyeCalibrated,
        ] {
            // The frames file records the serde name; the flag takes the same word.
            assert_eq!(serde_json::to_value(c).unwrap(), c.name());
            assert_eq!(c.name().parse::<CameraInput>(), Ok(c));
        }
        assert!("fisheye"
            .parse::<CameraInput>()
            .unwrap_err()
            .contains("fisheye-release"));
    }
}
