//! The frames MCAP (`liploc.frames/1`): one sequence (or shard) of preprocessed frames.
//!
//! Per frame, all with `log_time` = frame timestamp and `sequence` = frame index:
//! `/lidar/range` (`foxglove.RawImage`, `32FC1`, metres, 0 = no return),
//! `/camera/image` (`foxglove.RawImage`, `rgb8`), `/pose` (`foxglove.PoseInFrame`, absent
//! for a frame without a pose). A metadata record `liploc.frames` carries [`FramesMeta`];
//! calibration files travel as attachments. Chunks are zstd-compressed with CRCs, and
//! the summary section indexes chunks, messages, metadata and attachments.

use crate::format::FormatTag;
use crate::foxglove::{self, PoseInFrame, RawImage, Schema};
pub use crate::images::{RangeImage, RgbImage};
use crate::mcap_out::{mcap_error as mcap_err, McapOut};
use crate::pose::Pose;
use crate::provenance::Provenance;
use liploc_io::atomic::AtomicFile;
use liploc_io::error::{Error, Result};
use prost::Message as _;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};

pub const FRAMES_FORMAT: FormatTag = FormatTag::new("liploc.frames", 1);
pub const TOPIC_RANGE: &str = "/lidar/range";
pub const TOPIC_CAMERA: &str = "/camera/image";
pub const TOPIC_POSE: &str = "/pose";

/// One preprocessed frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// The dataset's own frame number (KITTI-360 numbering need not start at 0).
    pub index: u64,
    pub timestamp_ns: u64,
    pub range: RangeImage,
    pub camera: RgbImage,
    pub pose: Option<Pose>,
}

/// The `liploc.frames` metadata record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FramesMeta {
    /// `liploc.frames/1`
    pub format: String,
    /// `kitti`, `semantickitti`, `kitti360`, `kitti-raw`.
    pub dataset: String,
    pub sequence: String,
    pub source_root: String,
    /// Filled in by the writer.
    pub frame_count: u64,
    /// Filled in by the writer.
    pub frames_without_pose: u64,
    /// Frame numbers in file order. Filled in by the writer.
    pub frame_indices: Vec<u64>,
    /// Filled in by the writer, parallel to `frame_indices`.
    pub timestamps_ns: Vec<u64>,
    /// Every preprocessing parameter (range projection, crop, threshold, camera size).
    /// Later stages compare these to refuse mixing differently made frames.
    pub preprocessing: serde_json::Value,
    /// Indices into a pose's translation of the two ground-plane axes
    /// (KITTI camera frame: [0, 2]; KITTI-360 / KITTI raw world: [0, 1]).
    pub ground_axes: [usize; 2],
    /// What the poses are: which sensor, in which world frame.
    pub pose_frame: String,
    /// `[I, N]` when this file is shard I of N.
    pub shard: Option<[u32; 2]>,
    /// Counts gathered while making the file (points read, non-finite points dropped, ...).
    #[serde(default)]
    pub stats: serde_json::Value,
    pub provenance: Provenance,
}

/// Writes a frames MCAP atomically: nothing appears under the target name until
/// [`FramesWriter::finish`] succeeds.
pub struct FramesWriter {
    mcap: McapOut<AtomicFile>,
    path: PathBuf,
    range_channel: u16,
    camera_channel: u16,
    pose_channel: u16,
    indices: Vec<u64>,
    timestamps: Vec<u64>,
    without_pose: u64,
    version: u32,
}

impl FramesWriter {
    pub fn create(path: &Path) -> Result<Self> {
        Self::create_with_version(path, FRAMES_FORMAT.version)
    }

    // Tests write other versions to check that readers refuse them.
    #[doc(hidden)]
    pub fn create_with_version(path: &Path, version: u32) -> Result<Self> {
        let file = AtomicFile::create(path)?;
        let library = format!("liploc-core {}", env!("CARGO_PKG_VERSION"));
        let mut mcap = McapOut::new(path, file, &library)?;
        Ok(Self {
            range_channel: mcap.channel(TOPIC_RANGE, Schema::RawImage)?,
            camera_channel: mcap.channel(TOPIC_CAMERA, Schema::RawImage)?,
            pose_channel: mcap.channel(TOPIC_POSE, Schema::PoseInFrame)?,
            mcap,
            path: path.to_path_buf(),
            indices: Vec::new(),
            timestamps: Vec::new(),
            without_pose: 0,
            version,
        })
    }

    /// Attach a file (calibration) under its name.
    pub fn attach(&mut self, name: &str, media_type: &str, data: &[u8]) -> Result<()> {
        self.mcap.attach(name, media_type, data)
    }

    pub fn write_frame(&mut self, frame: &Frame) -> Result<()> {
        let sequence = u32::try_from(frame.index).map_err(|_| {
            Error::invalid_frame(&self.path, frame.index, "frame index does not fit in u32")
        })?;
        let ts = frame.timestamp_ns;
        let mcap = &mut self.mcap;
        let mut put = |channel: u16, bytes: Vec<u8>| {
            mcap.put(channel, sequence, ts, &bytes)
                .map_err(|e| e.with_frame(frame.index))
        };
        put(
            self.range_channel,
            foxglove::range_image(&frame.range, ts, "lidar").encode_to_vec(),
        )?;
        put(
            self.camera_channel,
            foxglove::rgb_image(&frame.camera, ts, "camera").encode_to_vec(),
        )?;
        match &frame.pose {
            Some(p) => put(
                self.pose_channel,
                foxglove::pose_in_frame(p, ts, "world").encode_to_vec(),
            )?,
            None => self.without_pose += 1,
        }
        self.indices.push(frame.index);
        self.timestamps.push(ts);
        Ok(())
    }

    /// Write the metadata record (counts filled in), the summary, and rename into place.
    pub fn finish(mut self, mut meta: FramesMeta) -> Result<FramesMeta> {
        meta.format = format!("{}/{}", FRAMES_FORMAT.name, self.version);
        meta.frame_count = self.indices.len() as u64;
        meta.frames_without_pose = self.without_pose;
        meta.frame_indices = std::mem::take(&mut self.indices);
        meta.timestamps_ns = std::mem::take(&mut self.timestamps);
        let json = serde_json::to_string(&meta).expect("metadata serialises");
        let fields = BTreeMap::from([("meta".to_string(), json)]);
        self.mcap.metadata(FRAMES_FORMAT, self.version, fields)?;
        self.mcap.finish()?.commit()?;
        Ok(meta)
    }
}

/// Reads a frames MCAP: metadata and attachments, frames by index (through the chunk
/// index), or all frames in order (streaming, one chunk decompressed at a time).
pub struct FramesReader {
    path: PathBuf,
    data: memmap2::Mmap,
    summary: mcap::Summary,
    meta: FramesMeta,
    /// Chunk indexes sorted by file offset.
    chunks: Vec<mcap::records::ChunkIndex>,
    position_of: BTreeMap<u64, usize>,
}

/// One attachment of a frames file.
#[derive(Debug, Clone, PartialEq)]
pub struct FramesAttachment {
    pub name: String,
    pub media_type: String,
    pub data: Vec<u8>,
}

impl FramesReader {
    pub fn open(path: &Path) -> Result<Self> {
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        // SAFETY: the file is opened read-only; liploc never modifies a frames file in
        // place (writers rename a new file over it), so the mapping stays valid.
        let data = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
        if data.len() < 8 || &data[..8] != mcap::MAGIC {
            return Err(Error::Format {
                path: path.to_path_buf(),
                expected: format!("an MCAP file ({FRAMES_FORMAT})"),
                found: "no MCAP magic at the start".into(),
            });
        }
        let summary = mcap::Summary::read(&data)
            .map_err(|e| mcap_err(path, e))?
            .ok_or_else(|| {
                Error::invalid(path, "MCAP has no summary section (truncated or unindexed)")
            })?;
        let index = summary
            .metadata_indexes
            .iter()
            .find(|m| m.name == FRAMES_FORMAT.name)
            .ok_or_else(|| Error::Format {
                path: path.to_path_buf(),
                expected: FRAMES_FORMAT.to_string(),
                found: "an MCAP without a liploc.frames metadata record".into(),
            })?;
        let record = mcap::read::metadata(&data, index).map_err(|e| mcap_err(path, e))?;
        let get = |k: &str| record.metadata.get(k).map(String::as_str).unwrap_or("?");
        FRAMES_FORMAT.check(path, get("format"), get("version"))?;
        let meta: FramesMeta = serde_json::from_str(get("meta"))
            .map_err(|e| Error::invalid(path, format!("bad liploc.frames metadata: {e}")))?;
        if meta.frame_indices.len() as u64 != meta.frame_count
            || meta.timestamps_ns.len() != meta.frame_indices.len()
        {
            return Err(Error::invalid(path, "metadata frame table is inconsistent"));
        }
        let mut chunks = summary.chunk_indexes.clone();
        chunks.sort_by_key(|c| c.chunk_start_offset);
        let position_of = meta
            .frame_indices
            .iter()
            .enumerate()
            .map(|(pos, &idx)| (idx, pos))
            .collect();
        Ok(Self {
            path: path.to_path_buf(),
            data,
            summary,
            meta,
            chunks,
            position_of,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn meta(&self) -> &FramesMeta {
        &self.meta
    }

    pub fn len(&self) -> usize {
        self.meta.frame_indices.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn attachments(&self) -> Result<Vec<FramesAttachment>> {
        self.summary
            .attachment_indexes
            .iter()
            .map(|index| {
                let a = mcap::read::attachment(&self.data, index)
                    .map_err(|e| mcap_err(&self.path, e))?;
                Ok(FramesAttachment {
                    name: a.name,
                    media_type: a.media_type,
                    data: a.data.into_owned(),
                })
            })
            .collect()
    }

    /// The frame with the dataset frame number `index`.
    pub fn frame(&self, index: u64) -> Result<Frame> {
        let pos = *self.position_of.get(&index).ok_or_else(|| {
            Error::Usage(format!(
                "{}: no frame {index} (the file holds {} frames)",
                self.path.display(),
                self.len()
            ))
        })?;
        let ts = self.meta.timestamps_ns[pos];
        let mut partial = PartialFrame::default();
        for chunk in self
            .chunks
            .iter()
            .filter(|c| c.message_start_time <= ts && ts <= c.message_end_time)
        {
            let messages = self
                .summary
                .stream_chunk(&self.data, chunk)
                .map_err(|e| mcap_err(&self.path, e).with_frame(index))?;
            for message in messages {
                let message = message.map_err(|e| mcap_err(&self.path, e).with_frame(index))?;
                if u64::from(message.sequence) == index {
                    partial.add(&self.path, &message)?;
                }
            }
        }
        partial.finish(&self.path, index)
    }

    /// All frames in file order, one chunk decompressed at a time.
    pub fn iter(&self) -> FrameIter<'_> {
        FrameIter {
            reader: self,
            next_chunk: 0,
            ready: VecDeque::new(),
            partial: None,
            failed: false,
            released_from: 0,
        }
    }
}

#[derive(Default)]
struct PartialFrame {
    index: u64,
    timestamp_ns: u64,
    range: Option<RangeImage>,
    camera: Option<RgbImage>,
    pose: Option<Pose>,
}

fn decode_raw(path: &Path, frame: u64, data: &[u8], encoding: &str, bpp: u32) -> Result<RawImage> {
    let img = RawImage::decode(data)
        .map_err(|e| Error::invalid_frame(path, frame, format!("bad RawImage: {e}")))?;
    if img.encoding != encoding {
        return Err(Error::invalid_frame(
            path,
            frame,
            format!("expected {encoding} image, found {}", img.encoding),
        ));
    }
    let expected = img.width as usize * img.height as usize * bpp as usize;
    if img.step != img.width * bpp || img.data.len() != expected {
        return Err(Error::invalid_frame(
            path,
            frame,
            format!(
                "{encoding} image {}x{} holds {} bytes, expected {expected}",
                img.width,
                img.height,
                img.data.len()
            ),
        ));
    }
    Ok(img)
}

impl PartialFrame {
    fn add(&mut self, path: &Path, message: &mcap::Message<'_>) -> Result<()> {
        let frame = u64::from(message.sequence);
        self.index = frame;
        self.timestamp_ns = message.log_time;
        match message.channel.topic.as_str() {
            TOPIC_RANGE => {
                let img = decode_raw(path, frame, &message.data, "32FC1", 4)?;
                let range_m = img
                    .data
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                self.range = Some(RangeImage {
                    width: img.width,
                    height: img.height,
                    range_m,
                });
            }
            TOPIC_CAMERA => {
                let img = decode_raw(path, frame, &message.data, "rgb8", 3)?;
                self.camera = Some(RgbImage {
                    width: img.width,
                    height: img.height,
                    data: img.data,
                });
            }
            TOPIC_POSE => {
                let msg = PoseInFrame::decode(message.data.as_ref()).map_err(|e| {
                    Error::invalid_frame(path, frame, format!("bad PoseInFrame: {e}"))
                })?;
                let pose = msg.pose.unwrap_or_default();
                let p = pose.position.unwrap_or_default();
                let q = pose.orientation.unwrap_or_default();
                self.pose = Some(Pose::from_translation_quaternion(
                    [p.x, p.y, p.z],
                    [q.x, q.y, q.z, q.w],
                ));
            }
            _ => {} // other topics are allowed and ignored
        }
        Ok(())
    }

    fn finish(self, path: &Path, index: u64) -> Result<Frame> {
        let missing = |what: &str| Error::invalid_frame(path, index, format!("no {what} message"));
        Ok(Frame {
            index,
            timestamp_ns: self.timestamp_ns,
            range: self.range.ok_or_else(|| missing(TOPIC_RANGE))?,
            camera: self.camera.ok_or_else(|| missing(TOPIC_CAMERA))?,
            pose: self.pose,
        })
    }
}

/// Streaming iterator over the frames of a file, in file order.
pub struct FrameIter<'a> {
    reader: &'a FramesReader,
    next_chunk: usize,
    ready: VecDeque<Frame>,
    partial: Option<PartialFrame>,
    failed: bool,
    /// Where the previous chunk began: its pages are released again with the next chunk's.
    released_from: usize,
}

impl FrameIter<'_> {
    fn read_next_chunk(&mut self) -> Result<()> {
        let reader = self.reader;
        let chunk = &reader.chunks[self.next_chunk];
        self.next_chunk += 1;
        let messages = reader
            .summary
            .stream_chunk(&reader.data, chunk)
            .map_err(|e| mcap_err(&reader.path, e))?;
        for message in messages {
            let message = message.map_err(|e| mcap_err(&reader.path, e))?;
            let frame = u64::from(message.sequence);
            if let Some(p) = &self.partial {
                if p.index != frame {
                    let done = self.partial.take().expect("checked");
                    let index = done.index;
                    self.ready.push_back(done.finish(&reader.path, index)?);
                }
            }
            let partial = self.partial.get_or_insert_with(PartialFrame::default);
            partial.add(&reader.path, &message)?;
        }
        // Streaming reads each chunk once: its pages leave this process's resident set
        // (the page cache keeps them), so reading a file end to end holds a chunk, not the
        // file. The kernel maps the cached pages around a faulting one too (fault-around,
        // 64 KiB by default): reading a chunk's first pages maps the previous chunk's last
        // ones again, and its last pages map the message index records after it, which are
        // never read. So each release runs from the previous chunk's start to the next
        // chunk's (without it, about 2 KB a frame stayed resident).
        // Best effort: a kernel that refuses only keeps them resident.
        let start = (chunk.chunk_start_offset as usize).min(reader.data.len());
        let end = match reader.chunks.get(self.next_chunk) {
            Some(next) => next.chunk_start_offset as usize,
            None => reader.data.len(),
        }
        .clamp(start, reader.data.len());
        let from = self.released_from.min(start);
        self.released_from = start;
        let len = end - from;
        // SAFETY: the mapping is a read-only view of a file nobody writes in place (see
        // `open`); dropped pages read back the same bytes when touched again, and no
        // borrow of this chunk's bytes outlives the loop above.
        let _ = unsafe {
            reader
                .data
                .unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, from, len)
        };
        Ok(())
    }
}

impl Iterator for FrameIter<'_> {
    type Item = Result<Frame>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if self.failed {
                return None;
            }
            if let Some(frame) = self.ready.pop_front() {
                return Some(Ok(frame));
            }
            if self.next_chunk < self.reader.chunks.len() {
                if let Err(e) = self.read_next_chunk() {
                    self.failed = true;
                    return Some(Err(e));
                }
                continue;
            }
            let done = self.partial.take()?;
            let index = done.index;
            return Some(done.finish(&self.reader.path, index));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn test_meta() -> FramesMeta {
        FramesMeta {
            format: String::new(),
            dataset: "kitti".into(),
            sequence: "08".into(),
            source_root: "/data/kitti".into(),
            frame_count: 0,
            frames_without_pose: 0,
            frame_indices: vec![],
            timestamps_ns: vec![],
            preprocessing: serde_json::json!({"crop": true, "width": 900}),
            ground_axes: [0, 2],
            pose_frame: "camera 0 in first camera 0".into(),
            shard: None,
            stats: serde_json::Value::Null,
            provenance: Provenance::new("test", "0", serde_json::json!({})),
        }
    }

    fn test_frame(index: u64, with_pose: bool) -> Frame {
        let (w, h) = (30u32, 8u32);
        let range_m = (0..w * h)
            .map(|i| (i as f32 * 0.37 + index as f32) % 50.0)
            .collect();
        let data = (0..16 * 12 * 3)
            .map(|i| ((i as u64 * 7 + index) % 251) as u8)
            .collect();
        Frame {
            index,
            timestamp_ns: 1_000_000_000 + index * 100_000_000,
            range: RangeImage {
                width: w,
                height: h,
                range_m,
            },
            camera: RgbImage {
                width: 16,
                height: 12,
                data,
            },
            pose: with_pose.then(|| {
                Pose::from_translation_quaternion(
                    [index as f64, 0.5, -2.0 * index as f64],
                    [0.0, 0.0, 0.0, 1.0],
                )
            }),
        }
    }

    fn write_file(path: &Path, frames: &[Frame]) -> FramesMeta {
        let mut w = FramesWriter::create(path).unwrap();
        w.attach("calib.txt", "text/plain", b"P2: 1 0 0").unwrap();
        for f in frames {
            w.write_frame(f).unwrap();
        }
        w.finish(test_meta()).unwrap()
    }

    #[test]
    fn round_trip_every_message_random_access_and_attachments() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.mcap");
        // Non-contiguous frame numbers starting above 0, one without pose.
        let frames: Vec<Frame> = [5u64, 6, 9, 10, 11]
            .iter()
            .map(|&i| test_frame(i, i != 9))
            .collect();
        write_file(&path, &frames);
        let reader = FramesReader::open(&path).unwrap();
        assert_eq!(reader.meta().frame_count, 5);
        assert_eq!(reader.meta().frames_without_pose, 1);
        assert_eq!(reader.meta().frame_indices, vec![5, 6, 9, 10, 11]);
        assert_eq!(reader.meta().format, "liploc.frames/1");
        let read: Vec<Frame> = reader.iter().map(|f| f.unwrap()).collect();
        assert_eq!(read.len(), frames.len());
        for (a, b) in read.iter().zip(&frames) {
            assert_eq!(a.index, b.index);
            assert_eq!(a.timestamp_ns, b.timestamp_ns);
            assert_eq!(a.range, b.range);
            assert_eq!(a.camera, b.camera);
            assert_eq!(a.pose.is_some(), b.pose.is_some());
            if let (Some(pa), Some(pb)) = (a.pose, b.pose) {
                assert_eq!(pa.translation(), pb.translation());
            }
        }
        assert_eq!(reader.frame(10).unwrap().range, frames[3].range);
        assert!(reader.frame(9).unwrap().pose.is_none());
        assert!(reader.frame(7).is_err());
        let att = reader.attachments().unwrap();
        assert_eq!(att.len(), 1);
        assert_eq!(att[0].name, "calib.txt");
        assert_eq!(att[0].data, b"P2: 1 0 0");
    }

    #[test]
    fn frames_spanning_many_chunks_are_reassembled() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big.mcap");
        let mut w = FramesWriter::create(&path).unwrap();
        let mut frames = Vec::new();
        for i in 0..40u64 {
            let mut f = test_frame(i, true);
            // ~230 KB of incompressible-ish range data per frame forces several chunks.
            f.range = RangeImage {
                width: 300,
                height: 192,
                range_m: (0..300 * 192)
                    .map(|k| ((k as u64 * 2654435761 + i * 97) % 50_000) as f32 / 1000.0)
                    .collect(),
            };
            w.write_frame(&f).unwrap();
            frames.push(f);
        }
        w.finish(test_meta()).unwrap();
        let reader = FramesReader::open(&path).unwrap();
        assert!(
            reader.chunks.len() > 3,
            "only {} chunks",
            reader.chunks.len()
        );
        let read: Vec<Frame> = reader.iter().map(|f| f.unwrap()).collect();
        assert_eq!(read, frames);
        assert_eq!(reader.frame(17).unwrap(), frames[17]);
    }

    #[test]
    fn corrupted_chunk_byte_is_detected() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.mcap");
        let frames: Vec<Frame> = (0..4).map(|i| test_frame(i, true)).collect();
        write_file(&path, &frames);
        let reader = FramesReader::open(&path).unwrap();
        let chunk = reader.chunks[0].clone();
        drop(reader);
        let mut bytes = std::fs::read(&path).unwrap();
        // Flip a byte in the middle of the first chunk's compressed records.
        let at = (chunk.chunk_start_offset + chunk.chunk_length / 2) as usize;
        bytes[at] ^= 0x5a;
        std::fs::write(&path, &bytes).unwrap();
        let reader = FramesReader::open(&path).unwrap();
        let results: Vec<_> = reader.iter().collect();
        assert!(
            results.iter().any(|r| r.is_err()),
            "corruption went unnoticed"
        );
        let err = results
            .into_iter()
            .find_map(|r| r.err())
            .unwrap()
            .to_string();
        assert!(err.contains("f.mcap"), "{err}");
    }

    #[test]
    fn newer_version_and_non_mcap_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("new.mcap");
        let mut w = FramesWriter::create_with_version(&path, 2).unwrap();
        w.write_frame(&test_frame(0, true)).unwrap();
        w.finish(test_meta()).unwrap();
        let err = FramesReader::open(&path).err().unwrap().to_string();
        assert!(
            err.contains("liploc.frames/2") && err.contains("new.mcap"),
            "{err}"
        );

        let junk = dir.path().join("junk.mcap");
        std::fs::write(&junk, b"definitely not an mcap file").unwrap();
        assert!(FramesReader::open(&junk).is_err());

        // A truncated file has lost its summary.
        let good = dir.path().join("good.mcap");
        write_file(&good, &[test_frame(0, true)]);
        let bytes = std::fs::read(&good).unwrap();
        let cut = dir.path().join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        assert!(FramesReader::open(&cut).is_err());
    }

    #[test]
    fn dropped_writer_leaves_no_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.mcap");
        {
            let mut w = FramesWriter::create(&path).unwrap();
            w.write_frame(&test_frame(0, true)).unwrap();
        }
        assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none());
    }
}
