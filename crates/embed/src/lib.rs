//! liploc-embed as a library: a checkpoint's encoder for one modality applied to every
//! frame of a frames file (eval mode, the checkpoint's own input transforms, no
//! augmentation), written as `liploc.embeddings/1`.

use burn::tensor::backend::Backend;
use liploc_core::embeddings::{Embeddings, Modality};
use liploc_core::frames::{Frame, FramesReader};
use liploc_core::json::differing_key;
use liploc_core::provenance::{hash_file, Provenance};
use liploc_core::{Error, Result};
use std::path::Path;

pub use liploc_checkpoint::{load_checkpoint, Checkpoint};

pub struct EmbedOptions {
    pub modality: Modality,
    pub batch: usize,
    pub shard: Option<(u32, u32)>,
    pub allow_mismatch: bool,
}

/// How many frames of `reader` a run with `shard` (`(I, N)`: frame number mod N == I)
/// embeds: what its progress counts to.
pub fn frames_to_embed(reader: &FramesReader, shard: Option<(u32, u32)>) -> usize {
    match shard {
        Some((i, n)) => reader
            .meta()
            .frame_indices
            .iter()
            .filter(|&&f| f % u64::from(n) == u64::from(i))
            .count(),
        None => reader.len(),
    }
}

/// The embeddings of `frames_path` without their rows (what the file's header says) and
/// how many rows there will be, after checking that the frames fit the checkpoint.
fn header<B: Backend>(
    ck: &Checkpoint<B>,
    frames_path: &Path,
    reader: &FramesReader,
    opts: &EmbedOptions,
) -> Result<(Embeddings, usize)> {
    let meta = reader.meta();
    let mismatch = differing_key(&ck.config.preprocessing, &meta.preprocessing);
    if meta.preprocessing != ck.config.preprocessing && !opts.allow_mismatch {
        return Err(Error::Usage(format!(
            "{} was preprocessed differently from the checkpoint's training frames ({} differs); \
             preprocess it the same way or pass --allow-mismatch",
            frames_path.display(),
            mismatch.unwrap_or_else(|| "?".into())
        )));
    }
    let rows = frames_to_embed(reader, opts.shard);
    if rows == 0 {
        return Err(Error::Usage(format!(
            "{}: no frames to embed",
            frames_path.display()
        )));
    }
    let m = &ck.config.train.model;
    let size = match opts.modality {
        Modality::Camera => m.camera_input,
        Modality::Lidar => m.lidar_input,
    };
    let frames_hash = hash_file(frames_path)?;
    let mut provenance = Provenance::new(
        "liploc-embed",
        env!("CARGO_PKG_VERSION"),
        serde_json::json!({
            "modality": opts.modality.name(),
            "shard": opts.shard,
            "allow_mismatch": opts.allow_mismatch && mismatch.is_some(),
            "preprocessing_mismatch": mismatch,
            "input_size": size,
        }),
    );
    provenance.inputs.push(liploc_core::provenance::InputHash {
        path: frames_path.display().to_string(),
        blake3: frames_hash.clone(),
    });
    let header = Embeddings {
        modality: opts.modality,
        dataset: meta.dataset.clone(),
        sequence: meta.sequence.clone(),
        dim: m.projection_dim,
        vectors: Vec::new(),
        frames: Vec::new(),
        positions: Vec::new(),
        normalized: m.normalize,
        ground_axes: meta.ground_axes,
        checkpoint_hash: ck.weights_hash.clone(),
        frames_hashes: vec![frames_hash],
        provenance,
    };
    Ok((header, rows))
}

/// One batch of embedded frames.
struct EmbeddedBatch {
    vectors: Vec<f32>,
    frames: Vec<i64>,
    positions: Vec<[f64; 3]>,
}

/// Every frame of `reader` to embed (in file order), encoded `opts.batch` at a time;
/// `sink` takes each batch, `progress` is called with frames done.
fn embed_batches<B: Backend>(
    ck: &Checkpoint<B>,
    reader: &FramesReader,
    opts: &EmbedOptions,
    device: &B::Device,
    mut progress: impl FnMut(usize),
    mut sink: impl FnMut(EmbeddedBatch) -> Result<()>,
) -> Result<()> {
    let encode = |pending: &mut Vec<Frame>| -> EmbeddedBatch {
        let vectors = match opts.modality {
            Modality::Camera => ck.encode_cameras(
                &pending.iter().map(|f| &f.camera).collect::<Vec<_>>(),
                device,
            ),
            Modality::Lidar => ck.encode_ranges(
                &pending.iter().map(|f| &f.range).collect::<Vec<_>>(),
                device,
            ),
        };
        let frames = pending.iter().map(|f| f.index as i64).collect();
        let positions = pending
            .drain(..)
            .map(|f| f.pose.map(|p| p.translation()).unwrap_or([f64::NAN; 3]))
            .collect();
        EmbeddedBatch {
            vectors,
            frames,
            positions,
        }
    };
    let mut pending: Vec<Frame> = Vec::new();
    let mut done = 0;
    for frame in reader.iter() {
        let frame = frame?;
        if let Some((i, n)) = opts.shard {
            if frame.index % u64::from(n) != u64::from(i) {
                continue;
            }
        }
        pending.push(frame);
        if pending.len() == opts.batch.max(1) {
            done += pending.len();
            sink(encode(&mut pending))?;
            progress(done);
        }
    }
    if !pending.is_empty() {
        done += pending.len();
        sink(encode(&mut pending))?;
    }
    progress(done);
    Ok(())
}

/// Embed the frames of `frames_path`; `progress` is called with frames done.
pub fn embed<B: Backend>(
    ck: &Checkpoint<B>,
    frames_path: &Path,
    opts: &EmbedOptions,
    device: &B::Device,
    progress: impl FnMut(usize),
) -> Result<Embeddings> {
    let reader = FramesReader::open(frames_path)?;
    let (mut out, rows) = header(ck, frames_path, &reader, opts)?;
    out.vectors.reserve(rows * out.dim);
    embed_batches(ck, &reader, opts, device, progress, |rows| {
        out.vectors.extend(rows.vectors);
        out.frames.extend(rows.frames);
        out.positions.extend(rows.positions);
        Ok(())
    })?;
    Ok(out)
}

/// What [`embed_to_file`] wrote.
pub struct Written {
    /// The file's header (its rows are in the file, not here).
    pub header: Embeddings,
    pub rows: usize,
    pub without_pose: usize,
}

/// [`embed`] written to `out` as the frames are embedded, so that memory stays that of
/// one batch whatever the drive's length; the file is the one [`Embeddings::write`] gives.
pub fn embed_to_file<B: Backend>(
    ck: &Checkpoint<B>,
    frames_path: &Path,
    opts: &EmbedOptions,
    device: &B::Device,
    progress: impl FnMut(usize),
    out: &Path,
) -> Result<Written> {
    let reader = FramesReader::open(frames_path)?;
    let (header, rows) = header(ck, frames_path, &reader, opts)?;
    let mut file = header.stream_to(out, rows)?;
    let mut without_pose = 0;
    embed_batches(ck, &reader, opts, device, progress, |batch| {
        without_pose += batch.positions.iter().filter(|p| p[0].is_nan()).count();
        file.push(&batch.vectors, &batch.frames, &batch.positions)
    })?;
    file.commit()?;
    Ok(Written {
        header,
        rows,
        without_pose,
    })
}

/// A LiDAR map (`liploc.map/1`) of the mapping drives `frames_paths`: their LiDAR
/// embeddings under `ck`, with full poses, in drive order and frame order.
pub fn build_map<B: Backend>(
    ck: &Checkpoint<B>,
    frames_paths: &[std::path::PathBuf],
    batch: usize,
    device: &B::Device,
    mut progress: impl FnMut(usize),
) -> Result<liploc_core::map::Map> {
    use liploc_core::map::{Map, MapDrive};
    let opts = EmbedOptions {
        modality: Modality::Lidar,
        batch,
        shard: None,
        allow_mismatch: false,
    };
    let m = &ck.config.train.model;
    let mut map = Map {
        dim: m.projection_dim,
        vectors: Vec::new(),
        frames: Vec::new(),
        drive_of: Vec::new(),
        poses: Vec::new(),
        drives: Vec::new(),
        checkpoint_hash: ck.weights_hash.clone(),
        model: serde_json::to_value(m).expect("a model config serialises"),
        normalized: m.normalize,
        ground_axes: [0, 0],
        provenance: Provenance::new(
            "liploc-embed map",
            env!("CARGO_PKG_VERSION"),
            serde_json::json!({ "modality": "lidar", "batch": batch }),
        ),
    };
    let mut done = 0;
    for (d, path) in frames_paths.iter().enumerate() {
        let e = embed(ck, path, &opts, device, |n| progress(done + n))?;
        done += e.len();
        if d == 0 {
            map.ground_axes = e.ground_axes;
        } else if e.ground_axes != map.ground_axes {
            return Err(Error::Usage(format!(
                "{} has ground axes {:?}, the map's first drive {:?}: one map holds one world frame",
                path.display(),
                e.ground_axes,
                map.ground_axes
            )));
        }
        // Full poses (not only positions), in the order embed read the frames.
        let reader = FramesReader::open(path)?;
        for frame in reader.iter() {
            map.poses.push(frame?.pose);
        }
        map.vectors.extend(&e.vectors);
        map.frames.extend(&e.frames);
        map.drive_of.extend(std::iter::repeat_n(d, e.len()));
        map.drives.push(MapDrive {
            dataset: e.dataset.clone(),
            sequence: e.sequence.clone(),
            frames_blake3: e.frames_hashes[0].clone(),
        });
        map.provenance.inputs.extend(e.provenance.inputs.clone());
    }
    if map.poses.len() != map.frames.len() {
        return Err(Error::Usage(
            "frames and poses disagree while building the map".into(),
        ));
    }
    Ok(map)
}
