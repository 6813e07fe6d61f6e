//! liploc-preprocess as a library: one dataset sequence -> one frames MCAP
//! (`liploc.frames/1`). Each frame's scan becomes the release's cropped range image
//! (liploc-lidar), its camera image is resized to the model input, and its pose is
//! carried over. Frames are processed in parallel batches and written in order.

use liploc_core::frames::{Frame, FramesMeta, FramesWriter, RgbImage};
use liploc_core::provenance::{hash_bytes, hash_file, CombinedHash, Provenance};
use liploc_core::{error::read_file, Error, Result};
use liploc_datasets::{decode_image, parse_scan, FrameSource, Sequence};
use liploc_lidar::{project, ProjectionParams};
use liploc_resize::resize_rgb8;
pub use liploc_resize::CameraResize;
use rayon::prelude::*;
use serde::Serialize;
use std::path::Path;

pub const TOOL: &str = "liploc-preprocess";

/// Everything that shapes the content of a frame (what later stages compare).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PreprocessParams {
    pub projection: ProjectionParams,
    pub camera_width: u32,
    pub camera_height: u32,
    pub camera_resize: CameraResize,
}

impl Default for PreprocessParams {
    fn default() -> Self {
        Self {
            projection: ProjectionParams::default(),
            camera_width: 224,
            camera_height: 224,
            camera_resize: CameraResize::Release,
        }
    }
}

impl PreprocessParams {
    pub fn to_json(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).expect("params serialise");
        // Recorded so a reader knows how the camera image was resized and what 0 means.
        v["camera_resize_rule"] = self.camera_resize.describe().into();
        v["range_encoding"] = "32FC1 metres, 0 = no return".into();
        v
    }
}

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

/// One frame from its files; also returns the content hashes of the two files.
pub fn process_frame(
    src: &FrameSource,
    params: &PreprocessParams,
    image_size: Option<(u32, u32, u64)>,
) -> Result<(Frame, FrameStats, [String; 2])> {
    let scan_bytes = read_file(&src.scan_path)?;
    let scan = parse_scan(&src.scan_path, &scan_bytes).map_err(|e| e.with_frame(src.index))?;
    let image_bytes = read_file(&src.image_path)?;
    let camera =
        decode_image(&src.image_path, &image_bytes).map_err(|e| e.with_frame(src.index))?;
    // One camera: every image of a sequence has the size of the first.
    if let Some((w, h, first)) = image_size {
        if (camera.width, camera.height) != (w, h) {
            return Err(Error::invalid_frame(
                &src.image_path,
                src.index,
                format!(
                    "camera image is {}x{} but the sequence's first (frame {first}) is {w}x{h}",
                    camera.width, camera.height
                ),
            ));
        }
    }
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
    Ok((
        frame,
        stats,
        [hash_bytes(&scan_bytes), hash_bytes(&image_bytes)],
    ))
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
        }),
    );
    for c in &seq.calibration {
        liploc_datasets::calib::check_numeric(&c.path)?;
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
    let first = frames[0];
    let (w, h) = liploc_datasets::read_image_size(&first.image_path)
        .map_err(|e| e.with_frame(first.index))?;
    let image_size = Some((w, h, first.index));
    let mut done = 0;
    for chunk in frames.chunks(batch) {
        let results: Vec<Result<_>> = chunk
            .par_iter()
            .map(|f| process_frame(f, params, image_size))
            .collect();
        for (src, result) in chunk.iter().zip(results) {
            let (frame, stats, [scan_hash, image_hash]) = result?;
            combined.add(&src.scan_path.display().to_string(), &scan_hash);
            combined.add(&src.image_path.display().to_string(), &image_hash);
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
            stats
        },
        provenance,
    };
    let meta = writer.finish(meta)?;
    Ok(Outcome { meta, stats: total })
}
