//! liploc-embed as a library: a checkpoint's encoder for one modality applied to every
//! frame of a frames file (eval mode, the checkpoint's own input transforms, no
//! augmentation), written as `liploc.embeddings/1`; or an ensemble of checkpoints, each
//! frame's normalised embeddings of every checkpoint side by side (see [`Ensemble`]).

use burn::tensor::backend::Backend;
use liploc_core::embeddings::{Embeddings, Modality};
use liploc_core::frames::{Frame, FramesReader};
use liploc_core::json::differing_key;
use liploc_core::names::Named;
use liploc_core::pose::Pose;
use liploc_core::provenance::{hash_file, Provenance};
use liploc_core::{Error, Result};
use std::path::{Path, PathBuf};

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

/// Several checkpoints embedding as one: a frame's embedding is each checkpoint's
/// normalised embedding in turn, scaled by 1/sqrt(K), so that it has unit length and its
/// cosine with another is the mean of the K checkpoints' cosines. One checkpoint is the
/// plain case (its embedding as it is).
pub struct Ensemble<'a, B: Backend> {
    members: Vec<&'a Checkpoint<B>>,
    /// The members' run directories, for messages and provenance.
    runs: Vec<PathBuf>,
}

impl<'a, B: Backend> Ensemble<'a, B> {
    /// One checkpoint, embedding as itself.
    pub fn one(ck: &'a Checkpoint<B>, run: &Path) -> Self {
        Ensemble {
            members: vec![ck],
            runs: vec![run.to_path_buf()],
        }
    }

    /// The checkpoints of `runs` (in order) as one. Refuses members whose embeddings are
    /// not normalised (their lengths would weigh them), or that were trained on
    /// differently preprocessed frames.
    pub fn new(members: Vec<(PathBuf, &'a Checkpoint<B>)>) -> Result<Self> {
        assert!(!members.is_empty(), "an ensemble of no checkpoint");
        let (runs, members): (Vec<PathBuf>, Vec<&Checkpoint<B>>) = members.into_iter().unzip();
        if members.len() > 1 {
            for (run, ck) in runs.iter().zip(&members) {
                if !ck.config.train.model.normalize {
                    return Err(Error::Usage(format!(
                        "{}: an ensemble needs normalised embeddings; this run's are not",
                        run.display()
                    )));
                }
                let first = &members[0].config.preprocessing;
                if ck.config.preprocessing != *first {
                    return Err(Error::Usage(format!(
                        "{} and {} were trained on differently preprocessed frames ({} differs); \
                         an ensemble embeds one frames file for all",
                        runs[0].display(),
                        run.display(),
                        differing_key(first, &ck.config.preprocessing)
                            .unwrap_or_else(|| "?".into())
                    )));
                }
            }
        }
        Ok(Ensemble { members, runs })
    }

    fn first(&self) -> &Checkpoint<B> {
        self.members[0]
    }

    /// The embedding width: the members' widths added.
    pub fn dim(&self) -> usize {
        self.members
            .iter()
            .map(|ck| ck.config.train.model.projection_dim)
            .sum()
    }

    /// What names the weights: the checkpoint's blake3, or for an ensemble the blake3 of
    /// its members' in order (`ensemble:` before it), so that embeddings of one ensemble
    /// match each other and no single checkpoint's.
    pub fn weights_hash(&self) -> String {
        match self.members.as_slice() {
            [one] => one.weights_hash.clone(),
            many => {
                let joined: Vec<&str> = many.iter().map(|ck| ck.weights_hash.as_str()).collect();
                format!(
                    "ensemble:{}",
                    liploc_core::provenance::hash_bytes(joined.join(",").as_bytes())
                )
            }
        }
    }

    /// Each member's encoder applied to the same inputs, rows joined as described above.
    fn encode(&self, encode: impl Fn(&Checkpoint<B>) -> Vec<f32>) -> Vec<f32> {
        if let [one] = self.members.as_slice() {
            return encode(one);
        }
        let scale = 1.0 / (self.members.len() as f32).sqrt();
        let parts: Vec<(usize, Vec<f32>)> = self
            .members
            .iter()
            .map(|ck| (ck.config.train.model.projection_dim, encode(ck)))
            .collect();
        let rows = parts[0].1.len() / parts[0].0;
        let mut out = Vec::with_capacity(rows * self.dim());
        for r in 0..rows {
            for (dim, v) in &parts {
                out.extend(v[r * dim..(r + 1) * dim].iter().map(|x| x * scale));
            }
        }
        out
    }
}

/// The embeddings of `frames_path` without their rows (what the file's header says) and
/// how many rows there will be, after checking that the frames fit the checkpoint.
fn header<B: Backend>(
    models: &Ensemble<B>,
    frames_path: &Path,
    reader: &FramesReader,
    opts: &EmbedOptions,
) -> Result<(Embeddings, usize)> {
    let ck = models.first();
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
            "ensemble": (models.members.len() > 1).then(|| models
                .runs
                .iter()
                .zip(&models.members)
                .map(|(run, ck)| serde_json::json!({"run": run.display().to_string(), "weights_blake3": ck.weights_hash}))
                .collect::<Vec<_>>()),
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
        dim: models.dim(),
        vectors: Vec::new(),
        frames: Vec::new(),
        positions: Vec::new(),
        normalized: m.normalize,
        ground_axes: meta.ground_axes,
        checkpoint_hash: models.weights_hash(),
        frames_hashes: vec![frames_hash],
        provenance,
    };
    Ok((header, rows))
}

/// One batch of embedded frames.
struct EmbeddedBatch {
    vectors: Vec<f32>,
    frames: Vec<i64>,
    poses: Vec<Option<Pose>>,
}

impl EmbeddedBatch {
    /// The poses' positions, NaN without a pose.
    fn positions(&self) -> Vec<[f64; 3]> {
        self.poses
            .iter()
            .map(|p| p.map(|p| p.translation()).unwrap_or([f64::NAN; 3]))
            .collect()
    }
}

/// Every frame of `reader` to embed (in file order), encoded `opts.batch` at a time;
/// `sink` takes each batch, `progress` is called with frames done.
fn embed_batches<B: Backend>(
    models: &Ensemble<B>,
    reader: &FramesReader,
    opts: &EmbedOptions,
    device: &B::Device,
    mut progress: impl FnMut(usize),
    mut sink: impl FnMut(EmbeddedBatch) -> Result<()>,
) -> Result<()> {
    let encode = |pending: &mut Vec<Frame>| -> EmbeddedBatch {
        let vectors = models.encode(|ck| match opts.modality {
            Modality::Camera => ck.encode_cameras(
                &pending.iter().map(|f| &f.camera).collect::<Vec<_>>(),
                device,
            ),
            Modality::Lidar => ck.encode_ranges(
                &pending.iter().map(|f| &f.range).collect::<Vec<_>>(),
                device,
            ),
        });
        let frames = pending.iter().map(|f| f.index as i64).collect();
        let poses = pending.drain(..).map(|f| f.pose).collect();
        EmbeddedBatch {
            vectors,
            frames,
            poses,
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
    let models = Ensemble::one(ck, Path::new(""));
    let (mut out, rows) = header(&models, frames_path, &reader, opts)?;
    out.vectors.reserve(rows * out.dim);
    embed_batches(&models, &reader, opts, device, progress, |rows| {
        out.positions.extend(rows.positions());
        out.vectors.extend(rows.vectors);
        out.frames.extend(rows.frames);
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

/// [`embed`] (by one checkpoint, or an ensemble) written to `out` as the frames are
/// embedded, so that memory stays that of one batch whatever the drive's length; the file
/// is the one [`Embeddings::write`] gives.
pub fn embed_to_file<B: Backend>(
    models: &Ensemble<B>,
    frames_path: &Path,
    opts: &EmbedOptions,
    device: &B::Device,
    progress: impl FnMut(usize),
    out: &Path,
) -> Result<Written> {
    let reader = FramesReader::open(frames_path)?;
    let (header, rows) = header(models, frames_path, &reader, opts)?;
    let mut file = header.stream_to(out, rows)?;
    let mut without_pose = 0;
    embed_batches(models, &reader, opts, device, progress, |batch| {
        without_pose += batch.poses.iter().filter(|p| p.is_none()).count();
        file.push(&batch.vectors, &batch.frames, &batch.positions())
    })?;
    file.commit()?;
    Ok(Written {
        header,
        rows,
        without_pose,
    })
}

/// What [`map_to_file`] wrote.
pub struct MapWritten {
    pub entries: usize,
    pub dim: usize,
    pub drives: usize,
    pub without_pose: usize,
}

/// How [`map_to_file`] embeds.
#[derive(Debug, Clone, Copy)]
pub struct MapOptions {
    /// Frames per forward pass.
    pub batch: usize,
    /// Shard (i, n): only frames with number mod n == i (`Map::merge` joins the shards).
    pub shard: Option<(u32, u32)>,
}

/// A LiDAR map (`liploc.map/1`) of the mapping drives `frames_paths`, written to `out` as
/// it is embedded: their LiDAR embeddings under `ck`, with full poses, in drive order and
/// frame order. Every drive is checked (preprocessing, world frame) before the first
/// frame is embedded, and memory stays that of one batch however long the drives.
pub fn map_to_file<B: Backend>(
    ck: &Checkpoint<B>,
    frames_paths: &[std::path::PathBuf],
    map_opts: MapOptions,
    device: &B::Device,
    mut progress: impl FnMut(usize),
    out: &Path,
) -> Result<MapWritten> {
    use liploc_core::map::{Map, MapDrive};
    let MapOptions { batch, shard } = map_opts;
    let opts = EmbedOptions {
        modality: Modality::Lidar,
        batch,
        shard,
        allow_mismatch: false,
    };
    let models = Ensemble::one(ck, Path::new(""));
    let m = &ck.config.train.model;
    let mut map = Map {
        dim: models.dim(),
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
            serde_json::json!({ "modality": "lidar", "batch": batch, "shard": shard }),
        ),
    };
    let mut readers = Vec::new();
    let mut rows = 0;
    for (d, path) in frames_paths.iter().enumerate() {
        let reader = FramesReader::open(path)?;
        let (e, n) = header(&models, path, &reader, &opts)?;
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
        map.drives.push(MapDrive {
            dataset: e.dataset,
            sequence: e.sequence,
            frames_blake3: e.frames_hashes[0].clone(),
        });
        map.provenance.inputs.extend(e.provenance.inputs);
        rows += n;
        readers.push(reader);
    }
    let mut file = map.stream_to(out, rows)?;
    let mut done = 0;
    for (d, reader) in readers.iter().enumerate() {
        let before = done;
        embed_batches(
            &models,
            reader,
            &opts,
            device,
            |n| progress(before + n),
            |batch| {
                done += batch.frames.len();
                file.push(d, &batch.vectors, &batch.frames, &batch.poses)
            },
        )?;
    }
    let without_pose = file.without_pose();
    file.commit()?;
    Ok(MapWritten {
        entries: rows,
        dim: map.dim,
        drives: map.drives.len(),
        without_pose,
    })
}
