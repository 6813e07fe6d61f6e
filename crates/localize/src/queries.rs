//! The query images: read from PNG/JPEG files or a frames file, brought to the frames'
//! camera size, embedded.

use burn::tensor::backend::Backend;
use liploc_checkpoint::Checkpoint;
use liploc_core::frames::{FramesReader, RgbImage};
use liploc_core::names::{parse_named, Named};
use liploc_core::pose::Pose;
use liploc_core::provenance::{hash_bytes, hash_file, CombinedHash, InputHash};
use liploc_core::{Error, Result};
use liploc_datasets::CameraInput;
use liploc_io::error::read_file;
use liploc_resize::{resize_rgb8, CameraResize};
use liploc_rosbag::camera;
use liploc_rosbag::wire::header_of;
use liploc_rosbag::{RawMessage, Recording, Topic};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Timestamps of image files, which carry none: 10 Hz in file order (KITTI's rate).
pub const IMAGE_PERIOD_NS: u64 = 100_000_000;

/// How a new image is brought to the size of the checkpoint's camera frames: the rule
/// and size its training frames were preprocessed with (`preprocessing.camera_resize`,
/// `camera_width`, `camera_height`); the aspect ratio is not kept, nothing is cropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct CameraPrep {
    pub width: u32,
    pub height: u32,
    pub rule: CameraResize,
}

/// Which camera input a `preprocessing` record was made from (`perspective` when it
/// predates the field).
pub fn camera_input(p: &serde_json::Value, source: &Path) -> Result<CameraInput> {
    match p.get("camera") {
        None => Ok(CameraInput::Perspective),
        Some(v) => v
            .as_str()
            .ok_or_else(|| format!("{v} is not a camera name"))
            .and_then(parse_named::<CameraInput>)
            .map_err(|e| Error::invalid(source, format!("preprocessing.camera: {e}"))),
    }
}

impl CameraPrep {
    /// From a checkpoint's (or frames file's) `preprocessing` record.
    pub fn from_preprocessing(p: &serde_json::Value, source: &Path) -> Result<Self> {
        let size = |key: &str| {
            p[key]
                .as_u64()
                .filter(|&v| v > 0 && v <= 1 << 15)
                .map(|v| v as u32)
                .ok_or_else(|| {
                    Error::invalid(
                        source,
                        format!("preprocessing does not record {key}: cannot size new images like the training frames"),
                    )
                })
        };
        let rule =
            serde_json::from_value::<CameraResize>(p["camera_resize"].clone()).map_err(|_| {
                Error::invalid(
                    source,
                    format!(
                        "preprocessing.camera_resize is {} (expected release or antialias)",
                        p["camera_resize"]
                    ),
                )
            })?;
        Ok(Self {
            width: size("camera_width")?,
            height: size("camera_height")?,
            rule,
        })
    }

    pub fn apply(&self, img: &RgbImage) -> RgbImage {
        RgbImage {
            width: self.width,
            height: self.height,
            data: resize_rgb8(
                &img.data,
                img.width,
                img.height,
                self.width,
                self.height,
                self.rule,
            ),
        }
    }
}

fn is_image_name(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
}

/// The image files named by `inputs`: a directory gives its PNG and JPEG files sorted
/// by name (the sequence order), a file is taken as it is; in the order given.
pub fn image_files(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for input in inputs {
        if input.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(input)
                .map_err(|e| Error::io(input, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_file() && is_image_name(p))
                .collect();
            if found.is_empty() {
                return Err(Error::Usage(format!(
                    "{}: no PNG or JPEG files (*.png, *.jpg, *.jpeg)",
                    input.display()
                )));
            }
            found.sort();
            files.extend(found);
        } else if input.is_file() {
            files.push(input.clone());
        } else {
            return Err(Error::io(
                input,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or directory"),
            ));
        }
    }
    Ok(files)
}

/// An 8-bit PNG or JPEG image as RGB (grey and alpha converted); the format is told by
/// the content, not the name.
pub fn read_image(path: &Path) -> Result<RgbImage> {
    decode_image(path, &read_file(path)?)
}

fn decode_image(path: &Path, bytes: &[u8]) -> Result<RgbImage> {
    let format = image::guess_format(bytes)
        .ok()
        .filter(|f| matches!(f, image::ImageFormat::Png | image::ImageFormat::Jpeg))
        .ok_or_else(|| Error::invalid(path, "not a PNG or JPEG image"))?;
    liploc_datasets::decode_image_as(path, bytes, format)
}

/// Where a query came from.
#[derive(Debug, Clone, PartialEq)]
pub enum QuerySource {
    Image(PathBuf),
    /// A frame (by frame number) of the frames file the queries were read from.
    Frame(u64),
    /// A message (by its position on the camera topic) of the recording read from.
    BagMessage(u64),
}

/// One query: its name, time and, from a frames file, its ground-truth pose.
#[derive(Debug, Clone, PartialEq)]
pub struct Query {
    /// The image's file name, or `frame N`.
    pub name: String,
    pub source: QuerySource,
    pub timestamp_ns: u64,
    pub ground_truth: Option<Pose>,
}

/// The embedded queries, in sequence order.
#[derive(Debug, Clone)]
pub struct Queries {
    pub list: Vec<Query>,
    /// Row-major, one embedding per query.
    pub vectors: Vec<f32>,
    /// The frames file, when the queries are its frames.
    pub frames_path: Option<PathBuf>,
    /// The recording and camera topic, when the queries are its images.
    pub bag: Option<(PathBuf, String)>,
    /// Every input read, with its blake3.
    pub inputs: Vec<InputHash>,
}

impl Queries {
    pub fn len(&self) -> usize {
        self.list.len()
    }
    pub fn is_empty(&self) -> bool {
        self.list.is_empty()
    }

    /// Each query's camera image as given (the file read again, or the frame's camera
    /// image), in order: for the output MCAP.
    pub fn for_each_image(&self, mut f: impl FnMut(usize, RgbImage) -> Result<()>) -> Result<()> {
        if let Some((bag, topic)) = &self.bag {
            let mut i = 0;
            return Recording::open(bag)?.for_each(&[topic], |m| {
                let img = decode_bag_image(&m)?;
                i += 1;
                f(i - 1, img)
            });
        }
        match &self.frames_path {
            Some(path) => {
                for (i, frame) in FramesReader::open(path)?.iter().enumerate() {
                    f(i, frame?.camera)?;
                }
            }
            None => {
                for (i, q) in self.list.iter().enumerate() {
                    if let QuerySource::Image(p) = &q.source {
                        f(i, read_image(p)?)?;
                    }
                }
            }
        }
        Ok(())
    }
}

/// Embed the image files `files` (in this order), `batch` per forward pass; `progress`
/// is called with the number done.
pub fn embed_images<B: Backend>(
    ck: &Checkpoint<B>,
    files: &[PathBuf],
    prep: CameraPrep,
    batch: usize,
    device: &B::Device,
    mut progress: impl FnMut(usize),
) -> Result<Queries> {
    let mut out = Queries {
        list: Vec::with_capacity(files.len()),
        vectors: Vec::new(),
        frames_path: None,
        bag: None,
        inputs: Vec::with_capacity(files.len()),
    };
    for chunk in files.chunks(batch.max(1)) {
        let read: Vec<(RgbImage, String)> = chunk
            .par_iter()
            .map(|p| {
                let bytes = read_file(p)?;
                Ok((prep.apply(&decode_image(p, &bytes)?), hash_bytes(&bytes)))
            })
            .collect::<Result<_>>()?;
        out.vectors
            .extend(ck.encode_cameras(&read.iter().map(|(i, _)| i).collect::<Vec<_>>(), device));
        for (p, (_, hash)) in chunk.iter().zip(read) {
            let n = out.list.len() as u64;
            out.list.push(Query {
                name: p
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_else(|| p.display().to_string()),
                source: QuerySource::Image(p.clone()),
                timestamp_ns: n * IMAGE_PERIOD_NS,
                ground_truth: None,
            });
            out.inputs.push(InputHash {
                path: p.display().to_string(),
                blake3: hash,
            });
        }
        progress(out.list.len());
    }
    Ok(out)
}

/// Embed the camera images of a frames file; its frames must have been made from the
/// checkpoint's camera input (`camera`), at its camera size by its rule (`prep`), and be
/// in frame order.
pub fn embed_frames<B: Backend>(
    ck: &Checkpoint<B>,
    path: &Path,
    camera: CameraInput,
    prep: CameraPrep,
    batch: usize,
    device: &B::Device,
    mut progress: impl FnMut(usize),
) -> Result<Queries> {
    let reader = FramesReader::open(path)?;
    let made = CameraPrep::from_preprocessing(&reader.meta().preprocessing, path)?;
    let made_from = camera_input(&reader.meta().preprocessing, path)?;
    if made_from != camera {
        return Err(Error::Usage(format!(
            "{}: camera frames are from the {} camera, the checkpoint was trained on {}; \
             preprocess the drive with liploc-preprocess --camera {}",
            path.display(),
            made_from.name(),
            camera.name(),
            camera.name()
        )));
    }
    if made != prep {
        return Err(Error::Usage(format!(
            "{}: camera frames are {}x{} ({} resize), the checkpoint's {}x{} ({}); \
             preprocess the drive as the training frames, or pass its images with --images",
            path.display(),
            made.width,
            made.height,
            made.rule.name(),
            prep.width,
            prep.height,
            prep.rule.name()
        )));
    }
    if reader.meta().frame_indices.windows(2).any(|w| w[0] >= w[1]) {
        return Err(Error::invalid(
            path,
            "frames are not in increasing frame order; queries are one drive in order",
        ));
    }
    let mut out = Queries {
        list: Vec::with_capacity(reader.len()),
        vectors: Vec::new(),
        frames_path: Some(path.to_path_buf()),
        bag: None,
        inputs: vec![InputHash {
            path: path.display().to_string(),
            blake3: hash_file(path)?,
        }],
    };
    let mut pending = Vec::new();
    let mut frames = reader.iter().peekable();
    while let Some(frame) = frames.next() {
        pending.push(frame?);
        if pending.len() == batch.max(1) || frames.peek().is_none() {
            let images: Vec<&RgbImage> = pending.iter().map(|f| &f.camera).collect();
            out.vectors.extend(ck.encode_cameras(&images, device));
            for f in pending.drain(..) {
                out.list.push(Query {
                    name: format!("frame {}", f.index),
                    source: QuerySource::Frame(f.index),
                    timestamp_ns: f.timestamp_ns,
                    ground_truth: f.pose,
                });
            }
            progress(out.list.len());
        }
    }
    if out.is_empty() {
        return Err(Error::invalid(path, "no frames: nothing to localize"));
    }
    Ok(out)
}

/// The camera topic of a recording: the one named, or the only image topic there is.
pub fn bag_camera_topic(rec: &Recording, named: Option<&str>) -> Result<Topic> {
    let types = [camera::IMAGE, camera::COMPRESSED_IMAGE];
    let candidates = rec.topics_of(&types);
    let listing = |c: &[&Topic]| Recording::describe_topics(c);
    let t = match named {
        Some(n) => rec.topics.get(n).ok_or_else(|| {
            Error::Usage(format!(
                "{}: no topic {n} (--camera-topic); image topics:\n{}",
                rec.path.display(),
                listing(&candidates)
            ))
        })?,
        None => match candidates.as_slice() {
            [one] => *one,
            _ => {
                return Err(Error::Usage(format!(
                    "{}: {} image topics; name one with --camera-topic:\n{}",
                    rec.path.display(),
                    if candidates.is_empty() {
                        "no"
                    } else {
                        "several"
                    },
                    listing(&rec.topics.values().collect::<Vec<_>>())
                )))
            }
        },
    };
    if !types.contains(&t.msg_type.as_str()) {
        return Err(Error::Usage(format!(
            "{}: --camera-topic {} is a {}, not an image",
            rec.path.display(),
            t.name,
            t.msg_type
        )));
    }
    Ok(t.clone())
}

fn decode_bag_image(m: &RawMessage<'_>) -> Result<RgbImage> {
    let at = |e: String| {
        Error::invalid(
            m.file,
            format!(
                "topic {}, message logged at {} s: {e}",
                m.topic,
                m.log_time_ns as f64 * 1e-9
            ),
        )
    };
    camera::decode_camera(m.msg_type, m.encoding, m.data)
        .and_then(|c| c.to_rgb())
        .map_err(at)
}

/// Embed the images of a recording's camera topic, streaming; each query is stamped
/// with its image's header stamp, so the output plays beside the recording.
pub fn embed_bag<B: Backend>(
    ck: &Checkpoint<B>,
    rec: &Recording,
    topic: &Topic,
    prep: CameraPrep,
    batch: usize,
    device: &B::Device,
    mut progress: impl FnMut(usize),
) -> Result<Queries> {
    let mut out = Queries {
        list: Vec::new(),
        vectors: Vec::new(),
        frames_path: None,
        bag: Some((rec.path.clone(), topic.name.clone())),
        inputs: Vec::new(),
    };
    let mut combined = CombinedHash::default();
    let mut pending: Vec<(RgbImage, i64)> = Vec::new();
    let mut flush = |pending: &mut Vec<(RgbImage, i64)>, out: &mut Queries| {
        let images: Vec<&RgbImage> = pending.iter().map(|(i, _)| i).collect();
        out.vectors.extend(ck.encode_cameras(&images, device));
        for (_, stamp) in pending.drain(..) {
            let n = out.list.len() as u64;
            out.list.push(Query {
                name: format!("{} #{n}", topic.name),
                source: QuerySource::BagMessage(n),
                timestamp_ns: stamp.max(0) as u64,
                ground_truth: None,
            });
        }
        progress(out.list.len());
    };
    rec.for_each(&[&topic.name], |m| {
        let (stamp, _) = header_of(m.encoding, m.data).map_err(|e| Error::invalid(m.file, e))?;
        let img = decode_bag_image(&m)?;
        combined.add(&format!("{}@{stamp}", m.topic), &hash_bytes(m.data));
        pending.push((prep.apply(&img), stamp));
        if pending.len() == batch.max(1) {
            flush(&mut pending, &mut out);
        }
        Ok(())
    })?;
    if !pending.is_empty() {
        flush(&mut pending, &mut out);
    }
    if out.is_empty() {
        return Err(Error::invalid(
            &rec.path,
            format!("no message on {}: nothing to localize", topic.name),
        ));
    }
    out.inputs.push(InputHash {
        path: format!(
            "{} ({}, {} images)",
            rec.path.display(),
            topic.name,
            out.len()
        ),
        blake3: combined.finish(),
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_input_is_read_typed_and_a_bad_one_named() {
        let p = Path::new("run/config.json");
        let read = |v: serde_json::Value| camera_input(&v, p).map_err(|e| e.to_string());
        assert_eq!(read(serde_json::json!({})), Ok(CameraInput::Perspective));
        assert_eq!(
            read(serde_json::json!({"camera": "fisheye-release"})),
            Ok(CameraInput::FisheyeRelease)
        );
        for bad in [
            serde_json::json!({"camera": "pinhole"}),
            serde_json::json!({"camera": 3}),
        ] {
            let e = read(bad).unwrap_err();
            assert!(
                e.contains("run/config.json") && e.contains("preprocessing.camera"),
                "{e}"
            );
        }
        let e = read(serde_json::json!({"camera": "pinhole"})).unwrap_err();
        assert!(
            e.contains("perspective, fisheye-release, fisheye-calibrated"),
            "{e}"
        );
    }

    #[test]
    fn camera_prep_reads_the_preprocessing_record_and_names_what_is_missing() {
        let p = Path::new("run/config.json");
        let v = serde_json::json!({"camera_width": 160, "camera_height": 64, "camera_resize": "antialias"});
        let prep = CameraPrep::from_preprocessing(&v, p).unwrap();
        assert_eq!(
            (prep.width, prep.height, prep.rule),
            (160, 64, CameraResize::Antialias)
        );
        let e = CameraPrep::from_preprocessing(&serde_json::json!({"camera_resize": "release"}), p)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("run/config.json") && e.contains("camera_width"),
            "{e}"
        );
        let e = CameraPrep::from_preprocessing(
            &serde_json::json!({"camera_width": 1, "camera_height": 1, "camera_resize": "nearest"}),
            p,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("camera_resize"), "{e}");
        // The whole image is stretched to the size (both rules).
        let img = RgbImage {
            width: 4,
            height: 2,
            data: (0..24).map(|v| v as u8 * 10).collect(),
        };
        for rule in [CameraResize::Release, CameraResize::Antialias] {
            let out = CameraPrep {
                width: 2,
                height: 1,
                rule,
            }
            .apply(&img);
            assert_eq!((out.width, out.height, out.data.len()), (2, 1, 6));
        }
        // Halving 2x2 blocks by INTER_LINEAR averages them: the first block's red is
        // (0 + 30 + 120 + 150) / 4 = 75.
        let half = CameraPrep {
            width: 2,
            height: 1,
            rule: CameraResize::Release,
        }
        .apply(&img);
        assert_eq!(half.data[0], 75);
    }

    #[test]
    fn images_are_read_by_content_and_bad_ones_named() {
        let dir = tempfile::tempdir().unwrap();
        let rgb =
            image::RgbImage::from_fn(6, 4, |x, y| image::Rgb([x as u8 * 40, y as u8 * 60, 7]));
        rgb.save(dir.path().join("b.png")).unwrap();
        // A JPEG under a .png name is still read (by content); grey is made RGB.
        image::DynamicImage::ImageRgb8(rgb.clone())
            .save_with_format(dir.path().join("a.png"), image::ImageFormat::Jpeg)
            .unwrap();
        image::GrayImage::from_pixel(3, 2, image::Luma([99]))
            .save(dir.path().join("c.jpg"))
            .unwrap();
        std::fs::write(dir.path().join("notes.txt"), "not an image").unwrap();
        let files = image_files(&[dir.path().to_path_buf()]).unwrap();
        let names: Vec<_> = files
            .iter()
            .map(|p| p.file_name().unwrap().to_str().unwrap())
            .collect();
        assert_eq!(names, ["a.png", "b.png", "c.jpg"]);
        let png = read_image(&files[1]).unwrap();
        assert_eq!(png.data, rgb.into_raw());
        let jpeg = read_image(&files[0]).unwrap();
        assert_eq!((jpeg.width, jpeg.height), (6, 4));
        let grey = read_image(&files[2]).unwrap();
        assert!(
            grey.data.iter().all(|&v| (97..=101).contains(&v)),
            "{:?}",
            grey.data
        );
        // Truncated PNG and a text file: errors that name the file.
        let bytes = std::fs::read(&files[1]).unwrap();
        let cut = dir.path().join("cut.png");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let e = read_image(&cut).unwrap_err().to_string();
        assert!(e.contains("cut.png") && e.contains("PNG"), "{e}");
        let e = read_image(&dir.path().join("notes.txt"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("notes.txt") && e.contains("not a PNG or JPEG"),
            "{e}"
        );
        let empty = dir.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        assert!(image_files(&[empty])
            .unwrap_err()
            .to_string()
            .contains("no PNG or JPEG"));
        assert!(image_files(&[dir.path().join("missing")]).is_err());
    }
}
