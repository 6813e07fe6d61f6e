//! Embeddings (`liploc.embeddings/1`): one modality of one sequence (or shard).
//! Tensors `embeddings` [N, D] f32, `frame` [N] i64, `position` [N, 3] f64 (NaN without
//! pose); header metadata: modality, dataset, sequence, normalised, ground axes,
//! checkpoint hash, frames-file hash, provenance.

use crate::format::FormatTag;
use crate::names::Named;
use crate::provenance::Provenance;
use crate::shards::gather_rows;
use crate::tensorfile::{write_tensor_file, TensorData, TensorFile, TensorStream};
use liploc_io::error::{Error, Result};
use safetensors::tensor::Dtype;
use std::collections::HashMap;
use std::path::Path;

pub const EMBEDDINGS_FORMAT: FormatTag = FormatTag::new("liploc.embeddings", 1);

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Modality {
    Camera,
    Lidar,
}

crate::named!(
    Modality,
    "modality",
    Camera => "camera": "embeddings of the camera images",
    Lidar => "lidar": "embeddings of the LiDAR range images",
);

#[derive(Debug, Clone, PartialEq)]
pub struct Embeddings {
    pub modality: Modality,
    pub dataset: String,
    pub sequence: String,
    pub dim: usize,
    /// Row-major [N, dim].
    pub vectors: Vec<f32>,
    pub frames: Vec<i64>,
    /// [N] positions (x, y, z) in the sequence's world frame; NaN without pose.
    pub positions: Vec<[f64; 3]>,
    pub normalized: bool,
    pub ground_axes: [usize; 2],
    /// blake3 of the checkpoint's model weights.
    pub checkpoint_hash: String,
    /// blake3 of each frames file embedded.
    pub frames_hashes: Vec<String>,
    pub provenance: Provenance,
}

impl Embeddings {
    pub fn len(&self) -> usize {
        self.frames.len()
    }
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
    pub fn row(&self, i: usize) -> &[f32] {
        &self.vectors[i * self.dim..(i + 1) * self.dim]
    }

    /// The header metadata: everything but the three tensors.
    fn metadata(&self) -> HashMap<String, String> {
        let mut meta = HashMap::new();
        meta.insert("modality".into(), self.modality.name().into());
        meta.insert("dataset".into(), self.dataset.clone());
        meta.insert("sequence".into(), self.sequence.clone());
        meta.insert("normalized".into(), self.normalized.to_string());
        meta.insert(
            "ground_axes".into(),
            format!("{},{}", self.ground_axes[0], self.ground_axes[1]),
        );
        meta.insert("checkpoint_hash".into(), self.checkpoint_hash.clone());
        meta.insert("frames_hashes".into(), self.frames_hashes.join(","));
        meta.insert(
            "provenance".into(),
            serde_json::to_string(&self.provenance).expect("serialises"),
        );
        meta
    }

    /// A writer of these embeddings' file (`self` gives the header; its vectors are not
    /// read) for `rows` rows pushed as they are made: memory stays that of one batch. The
    /// file equals [`Self::write`]'s of the same rows byte for byte.
    pub fn stream_to(&self, path: &Path, rows: usize) -> Result<EmbeddingsStream> {
        let stream = TensorStream::create(
            path,
            EMBEDDINGS_FORMAT,
            &[
                ("embeddings", vec![rows, self.dim], Dtype::F32),
                ("frame", vec![rows], Dtype::I64),
                ("position", vec![rows, 3], Dtype::F64),
            ],
            self.metadata(),
        )?;
        Ok(EmbeddingsStream {
            stream,
            path: path.to_path_buf(),
            dim: self.dim,
            rows,
            frames: Vec::with_capacity(rows),
            positions: Vec::with_capacity(rows * 3),
        })
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        refuse_non_finite(
            path,
            &self.vectors,
            self.dim,
            &self.frames,
            "the model produced NaN or infinity for this frame; nothing written",
        )?;
        let n = self.len();
        let positions: Vec<f64> = self.positions.iter().flatten().copied().collect();
        let meta = self.metadata();
        write_tensor_file(
            path,
            EMBEDDINGS_FORMAT,
            vec![
                (
                    "embeddings",
                    vec![n, self.dim],
                    TensorData::F32(&self.vectors),
                ),
                ("frame", vec![n], TensorData::I64(&self.frames)),
                ("position", vec![n, 3], TensorData::F64(&positions)),
            ],
            meta,
        )
    }

    pub fn read(path: &Path) -> Result<Self> {
        let f = TensorFile::open(path, EMBEDDINGS_FORMAT)?;
        let (shape, vectors) = f.f32("embeddings")?;
        let (fshape, frames) = f.i64("frame")?;
        let (pshape, pos) = f.f64("position")?;
        if shape.len() != 2 || fshape != [shape[0]] || pshape != [shape[0], 3] {
            return Err(Error::invalid(path, format!("inconsistent shapes: embeddings {shape:?}, frame {fshape:?}, position {pshape:?}")));
        }
        let ground_axes = f.ground_axes()?;
        let modality = f
            .meta("modality")?
            .parse()
            .map_err(|e: String| Error::invalid(path, e))?;
        let provenance = f.provenance()?;
        let hashes = f.meta("frames_hashes")?;
        // A NaN would make every ranking that involves it arbitrary.
        refuse_non_finite(
            path,
            &vectors,
            shape[1],
            &frames,
            "embedding holds NaN or infinity; re-embed with a sound checkpoint",
        )?;
        Ok(Embeddings {
            modality,
            dataset: f.meta("dataset")?.into(),
            sequence: f.meta("sequence")?.into(),
            dim: shape[1],
            vectors,
            frames,
            positions: pos.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            normalized: f.meta("normalized")? == "true",
            ground_axes,
            checkpoint_hash: f.meta("checkpoint_hash")?.into(),
            frames_hashes: if hashes.is_empty() {
                vec![]
            } else {
                hashes.split(',').map(String::from).collect()
            },
            provenance,
        })
    }

    /// Concatenate shards of one sequence and modality (from one checkpoint), sorted by frame.
    pub fn merge(parts: Vec<(std::path::PathBuf, Embeddings)>) -> Result<Embeddings> {
        crate::shards::merge(parts)
    }
}

impl crate::shards::Sharded for Embeddings {
    type Key = i64;
    fn rows(&self) -> usize {
        self.len()
    }
    fn mismatch(&self, first: &Self) -> Option<String> {
        [
            (
                "modality",
                first.modality.name().to_string(),
                self.modality.name().to_string(),
            ),
            ("sequence", first.sequence.clone(), self.sequence.clone()),
            (
                "checkpoint",
                first.checkpoint_hash.clone(),
                self.checkpoint_hash.clone(),
            ),
            ("dimension", first.dim.to_string(), self.dim.to_string()),
        ]
        .into_iter()
        .find(|(_, a, b)| a != b)
        .map(|(what, a, b)| format!("{what} {b} vs {a}"))
    }
    fn append(&mut self, e: Self) {
        self.vectors.extend_from_slice(&e.vectors);
        self.frames.extend_from_slice(&e.frames);
        self.positions.extend_from_slice(&e.positions);
        self.frames_hashes.extend(e.frames_hashes);
    }
    fn key(&self, row: usize) -> i64 {
        self.frames[row]
    }
    fn describe(&self, row: usize) -> String {
        format!("frame {}", self.frames[row])
    }
    fn reorder(&mut self, order: &[usize]) {
        self.vectors = gather_rows(&self.vectors, self.dim, order);
        self.frames = gather_rows(&self.frames, 1, order);
        self.positions = gather_rows(&self.positions, 1, order);
    }
}

/// An embeddings file being written row block by row block ([`Embeddings::stream_to`]).
pub struct EmbeddingsStream {
    stream: TensorStream,
    path: std::path::PathBuf,
    dim: usize,
    rows: usize,
    frames: Vec<i64>,
    positions: Vec<f64>,
}

impl EmbeddingsStream {
    /// Appends rows: `vectors` [n, dim] of the frames `frames` at `positions`.
    pub fn push(&mut self, vectors: &[f32], frames: &[i64], positions: &[[f64; 3]]) -> Result<()> {
        assert_eq!(
            vectors.len(),
            frames.len() * self.dim,
            "one vector per frame"
        );
        assert_eq!(positions.len(), frames.len(), "one position per frame");
        if self.frames.len() + frames.len() > self.rows {
            return Err(Error::invalid(
                &self.path,
                format!("more than the {} rows announced", self.rows),
            ));
        }
        refuse_non_finite(
            &self.path,
            vectors,
            self.dim,
            frames,
            "the model produced NaN or infinity for this frame; nothing written",
        )?;
        let at = self.frames.len() * self.dim;
        self.stream
            .write_at("embeddings", at, TensorData::F32(vectors))?;
        self.frames.extend(frames);
        self.positions.extend(positions.iter().flatten());
        Ok(())
    }

    /// Writes the frame numbers and positions and renames the file into place; every
    /// announced row must have come.
    pub fn commit(mut self) -> Result<()> {
        if self.frames.len() != self.rows {
            return Err(Error::invalid(
                &self.path,
                format!(
                    "{} of the {} rows announced came; nothing written",
                    self.frames.len(),
                    self.rows
                ),
            ));
        }
        self.stream
            .write_at("frame", 0, TensorData::I64(&self.frames))?;
        self.stream
            .write_at("position", 0, TensorData::F64(&self.positions))?;
        self.stream.commit()
    }
}

/// Refuse `dim`-wide `vectors` with a non-finite value, naming the frame of its row.
pub(crate) fn refuse_non_finite(
    path: &Path,
    vectors: &[f32],
    dim: usize,
    frames: &[i64],
    message: &str,
) -> Result<()> {
    if dim == 0 {
        return Ok(());
    }
    match vectors
        .chunks_exact(dim)
        .position(|r| r.iter().any(|v| !v.is_finite()))
    {
        Some(row) => Err(Error::invalid_frame(
            path,
            frames[row].max(0) as u64,
            message,
        )),
        None => Ok(()),
    }
}

pub const TOPK_FORMAT: FormatTag = FormatTag::new("liploc.topk", 1);

/// Retrievals (`liploc.topk/1`): `index` [Q, K] i64 (rows of the database file) and
/// `score` [Q, K] f32, best first.
#[derive(Debug, Clone, PartialEq)]
pub struct TopK {
    pub queries: usize,
    pub k: usize,
    pub index: Vec<i64>,
    pub score: Vec<f32>,
    pub query_hash: String,
    pub database_hash: String,
    pub similarity: String,
    pub method: String,
    pub exclude_self: bool,
    pub provenance: Provenance,
}

impl TopK {
    pub fn write(&self, path: &Path) -> Result<()> {
        let mut meta = HashMap::new();
        meta.insert("query_hash".into(), self.query_hash.clone());
        meta.insert("database_hash".into(), self.database_hash.clone());
        meta.insert("similarity".into(), self.similarity.clone());
        meta.insert("method".into(), self.method.clone());
        meta.insert("k".into(), self.k.to_string());
        meta.insert("exclude_self".into(), self.exclude_self.to_string());
        meta.insert(
            "provenance".into(),
            serde_json::to_string(&self.provenance).expect("serialises"),
        );
        write_tensor_file(
            path,
            TOPK_FORMAT,
            vec![
                (
                    "index",
                    vec![self.queries, self.k],
                    TensorData::I64(&self.index),
                ),
                (
                    "score",
                    vec![self.queries, self.k],
                    TensorData::F32(&self.score),
                ),
            ],
            meta,
        )
    }

    pub fn read(path: &Path) -> Result<Self> {
        let f = TensorFile::open(path, TOPK_FORMAT)?;
        let (shape, index) = f.i64("index")?;
        let (sshape, score) = f.f32("score")?;
        if shape.len() != 2 || shape != sshape {
            return Err(Error::invalid(
                path,
                format!("index {shape:?} and score {sshape:?} disagree"),
            ));
        }
        if shape[1] == 0 {
            return Err(Error::invalid(path, "holds no retrievals (k = 0)"));
        }
        if index.iter().any(|&i| i < -1) {
            return Err(Error::invalid(path, "index holds rows below -1"));
        }
        Ok(TopK {
            queries: shape[0],
            k: shape[1],
            index,
            score,
            query_hash: f.meta("query_hash")?.into(),
            database_hash: f.meta("database_hash")?.into(),
            similarity: f.meta("similarity")?.into(),
            method: f.meta("method")?.into(),
            exclude_self: f.meta("exclude_self")? == "true",
            provenance: f.provenance()?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modalities_are_named_once() {
        crate::names::assert_names_round_trip::<Modality>();
    }

    fn sample(frames: Vec<i64>) -> Embeddings {
        let n = frames.len();
        Embeddings {
            modality: Modality::Lidar,
            dataset: "kitti".into(),
            sequence: "08".into(),
            dim: 3,
            vectors: (0..n * 3).map(|i| i as f32 * 0.5).collect(),
            positions: frames
                .iter()
                .map(|&f| {
                    if f == 2 {
                        [f64::NAN; 3]
                    } else {
                        [f as f64, 0.0, 1.0]
                    }
                })
                .collect(),
            frames,
            normalized: true,
            ground_axes: [0, 2],
            checkpoint_hash: "abc".into(),
            frames_hashes: vec!["h1".into()],
            provenance: Provenance::new("t", "0", serde_json::json!({})),
        }
    }

    #[test]
    fn embeddings_round_trip_and_merge() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("e.safetensors");
        let e = sample(vec![0, 2, 4]);
        e.write(&p).unwrap();
        let back = Embeddings::read(&p).unwrap();
        assert_eq!(back.vectors, e.vectors);
        assert_eq!(back.frames, e.frames);
        assert!(back.positions[1][0].is_nan());
        assert_eq!(back.positions[2], [4.0, 0.0, 1.0]);
        assert_eq!(back.ground_axes, [0, 2]);
        let merged =
            Embeddings::merge(vec![(p.clone(), sample(vec![1, 3])), (p.clone(), e)]).unwrap();
        assert_eq!(merged.frames, vec![0, 1, 2, 3, 4]);
        assert_eq!(merged.row(1), &[0.0, 0.5, 1.0]);
        // A top-K file is not an embeddings file.
        let t = dir.path().join("t.safetensors");
        TopK {
            queries: 1,
            k: 1,
            index: vec![0],
            score: vec![1.0],
            query_hash: "q".into(),
            database_hash: "d".into(),
            similarity: "cosine".into(),
            method: "exact".into(),
            exclude_self: false,
            provenance: Provenance::new("t", "0", serde_json::json!({})),
        }
        .write(&t)
        .unwrap();
        let err = Embeddings::read(&t).unwrap_err().to_string();
        assert!(
            err.contains("liploc.topk/1") && err.contains("liploc.embeddings/1"),
            "{err}"
        );
        assert_eq!(TopK::read(&t).unwrap().index, vec![0]);
    }

    #[test]
    fn a_streamed_file_is_the_written_one_byte_for_byte() {
        let dir = tempfile::tempdir().unwrap();
        let e = sample((0..7).collect());
        let whole = dir.path().join("whole.safetensors");
        e.write(&whole).unwrap();
        // Rows pushed in blocks of 3, 3 and 1.
        let streamed = dir.path().join("streamed.safetensors");
        let mut s = e.stream_to(&streamed, 7).unwrap();
        for rows in [0..3, 3..6, 6..7] {
            s.push(
                &e.vectors[rows.start * 3..rows.end * 3],
                &e.frames[rows.clone()],
                &e.positions[rows],
            )
            .unwrap();
        }
        assert!(!streamed.exists(), "visible before its last row");
        s.commit().unwrap();
        assert_eq!(
            std::fs::read(&streamed).unwrap(),
            std::fs::read(&whole).unwrap()
        );
        // Fewer rows than announced, or more: an error naming the file, nothing written.
        let short = dir.path().join("short.safetensors");
        let mut s = e.stream_to(&short, 7).unwrap();
        s.push(&e.vectors[..3], &e.frames[..1], &e.positions[..1])
            .unwrap();
        let err = s.commit().unwrap_err().to_string();
        assert!(
            err.contains("short.safetensors") && err.contains("1 of the 7 rows"),
            "{err}"
        );
        let mut s = e.stream_to(&short, 1).unwrap();
        let err = s
            .push(&e.vectors[..6], &e.frames[..2], &e.positions[..2])
            .unwrap_err();
        assert!(err.to_string().contains("more than the 1 rows"), "{err}");
        drop(s);
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left.len(), 2, "{left:?}");
    }

    #[test]
    fn non_finite_embeddings_are_refused_naming_the_frame() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("e.safetensors");
        let mut e = sample(vec![10, 11, 12]);
        e.vectors[4] = f32::NAN;
        let err = e.write(&p).unwrap_err().to_string();
        assert!(err.contains("frame 11") && err.contains("NaN"), "{err}");
        assert!(!p.exists());
    }
}
