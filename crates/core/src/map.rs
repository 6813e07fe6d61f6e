//! The LiDAR map (`liploc.map/1`, safetensors) that new camera images are placed in: the
//! LiDAR embeddings of one or more mapping drives with their full poses.
//!
//! | tensor | shape | type | meaning |
//! | --- | --- | --- | --- |
//! | `embeddings` | [N, D] | f32 | LiDAR embeddings |
//! | `frame` | [N] | i64 | frame numbers |
//! | `drive` | [N] | i64 | index into the `drives` metadata list |
//! | `pose` | [N, 7] | f64 | translation x, y, z (m) and quaternion x, y, z, w; NaN without pose |
//!
//! Header metadata: `format`, `version`, `drives` (JSON list of `{dataset, sequence,
//! frames_blake3}`), `checkpoint_hash` (blake3 of the weights that made it), `model`
//! (the run's model config, JSON), `normalized`, `ground_axes`, `provenance`.

use crate::embeddings::refuse_non_finite;
use crate::format::FormatTag;
use crate::pose::Pose;
use crate::provenance::Provenance;
use crate::shards::gather_rows;
use crate::tensorfile::{write_tensor_file, TensorData, TensorFile, TensorStream};
use liploc_io::error::{Error, Result};
use safetensors::tensor::Dtype;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

pub const MAP_FORMAT: FormatTag = FormatTag::new("liploc.map", 1);

/// One mapping drive of a map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapDrive {
    pub dataset: String,
    pub sequence: String,
    pub frames_blake3: String,
}

/// A map: entries in drive order, each drive in frame order. `vectors` is empty when
/// read by [`Map::read_entries`].
#[derive(Debug, Clone, PartialEq)]
pub struct Map {
    pub dim: usize,
    pub vectors: Vec<f32>,
    pub frames: Vec<i64>,
    /// Index into `drives` of each entry.
    pub drive_of: Vec<usize>,
    pub poses: Vec<Option<Pose>>,
    pub drives: Vec<MapDrive>,
    pub checkpoint_hash: String,
    pub model: serde_json::Value,
    pub normalized: bool,
    pub ground_axes: [usize; 2],
    pub provenance: Provenance,
}

impl Map {
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The header metadata: everything but the four tensors.
    fn metadata(&self) -> HashMap<String, String> {
        let mut meta = HashMap::new();
        meta.insert(
            "drives".into(),
            serde_json::to_string(&self.drives).expect("serialises"),
        );
        meta.insert("checkpoint_hash".into(), self.checkpoint_hash.clone());
        meta.insert("model".into(), self.model.to_string());
        meta.insert("normalized".into(), self.normalized.to_string());
        meta.insert(
            "ground_axes".into(),
            format!("{},{}", self.ground_axes[0], self.ground_axes[1]),
        );
        meta.insert(
            "provenance".into(),
            serde_json::to_string(&self.provenance).expect("serialises"),
        );
        meta
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        if self.is_empty() {
            return Err(Error::Usage(format!(
                "{}: a map needs at least one entry",
                path.display()
            )));
        }
        refuse_non_finite(
            path,
            &self.vectors,
            self.dim,
            &self.frames,
            "embedding holds NaN or infinity; nothing written",
        )?;
        let n = self.len();
        let poses: Vec<f64> = self.poses.iter().flat_map(pose_row).collect();
        let drive: Vec<i64> = self.drive_of.iter().map(|&d| d as i64).collect();
        write_tensor_file(
            path,
            MAP_FORMAT,
            vec![
                (
                    "embeddings",
                    vec![n, self.dim],
                    TensorData::F32(&self.vectors),
                ),
                ("frame", vec![n], TensorData::I64(&self.frames)),
                ("drive", vec![n], TensorData::I64(&drive)),
                ("pose", vec![n, 7], TensorData::F64(&poses)),
            ],
            self.metadata(),
        )
    }

    /// Merge shards of one map (`liploc-embed map --shard I/N` runs over the same drives
    /// with the same checkpoint): every entry once, in drive order, each drive in frame
    /// order, as the unsharded map holds them. The provenance is the first shard's, its
    /// shard replaced by the number of shards merged.
    pub fn merge(parts: Vec<(std::path::PathBuf, Map)>) -> Result<Map> {
        let shards = parts.len();
        let mut out = crate::shards::merge(parts)?;
        if let Some(p) = out.provenance.parameters.as_object_mut() {
            p.insert("shard".into(), serde_json::Value::Null);
            p.insert("merged_shards".into(), shards.into());
        }
        Ok(out)
    }

    /// A writer of this map's file (`self` gives the header: drives, model, provenance;
    /// its entries are not read) for `rows` entries pushed as they are embedded, so that
    /// memory stays that of one batch however long the drives. The file equals
    /// [`Self::write`]'s of the same entries byte for byte.
    pub fn stream_to(&self, path: &Path, rows: usize) -> Result<MapStream> {
        if rows == 0 {
            return Err(Error::Usage(format!(
                "{}: a map needs at least one entry",
                path.display()
            )));
        }
        let stream = TensorStream::create(
            path,
            MAP_FORMAT,
            &[
                ("embeddings", vec![rows, self.dim], Dtype::F32),
                ("frame", vec![rows], Dtype::I64),
                ("drive", vec![rows], Dtype::I64),
                ("pose", vec![rows, 7], Dtype::F64),
            ],
            self.metadata(),
        )?;
        Ok(MapStream {
            stream,
            path: path.to_path_buf(),
            dim: self.dim,
            drives: self.drives.len(),
            rows,
            pushed: 0,
            without_pose: 0,
        })
    }

    pub fn read(path: &Path) -> Result<Self> {
        Self::read_with(path, true).map(|(map, _)| map)
    }

    /// The map without its vectors (`vectors` left empty, `dim` set), and the file's
    /// [`TensorFile::identity`]: for a search through a saved index of the vectors, so
    /// that a large map opens without decoding them.
    pub fn read_entries(path: &Path) -> Result<(Self, String)> {
        Self::read_with(path, false)
    }

    fn read_with(path: &Path, with_vectors: bool) -> Result<(Self, String)> {
        let f = TensorFile::open(path, MAP_FORMAT)?;
        let (shape, vectors) = if with_vectors {
            f.f32("embeddings")?
        } else {
            (f.span("embeddings", Dtype::F32)?.0, Vec::new())
        };
        let (fshape, frames) = f.i64("frame")?;
        let (dshape, drive) = f.i64("drive")?;
        let (pshape, pose) = f.f64("pose")?;
        if shape.len() != 2
            || fshape != [shape[0]]
            || dshape != [shape[0]]
            || pshape != [shape[0], 7]
        {
            return Err(Error::invalid(path, format!("inconsistent shapes: embeddings {shape:?}, frame {fshape:?}, drive {dshape:?}, pose {pshape:?}")));
        }
        if shape[0] == 0 {
            return Err(Error::invalid(path, "the map is empty"));
        }
        if with_vectors {
            refuse_non_finite(
                path,
                &vectors,
                shape[1],
                &frames,
                "embedding holds NaN or infinity",
            )?;
        }
        let bad = |what: &str, e: &dyn std::fmt::Display| {
            Error::invalid(path, format!("bad {what}: {e}"))
        };
        let drives: Vec<MapDrive> =
            serde_json::from_str(f.meta("drives")?).map_err(|e| bad("drives", &e))?;
        if drive.iter().any(|&d| d < 0 || d as usize >= drives.len()) {
            return Err(Error::invalid(
                path,
                "an entry names a drive the map does not list",
            ));
        }
        let map = Map {
            dim: shape[1],
            vectors,
            frames,
            drive_of: drive.iter().map(|&d| d as usize).collect(),
            poses: pose
                .chunks_exact(7)
                .map(|p| {
                    p.iter().all(|v| v.is_finite()).then(|| {
                        Pose::from_translation_quaternion(
                            [p[0], p[1], p[2]],
                            [p[3], p[4], p[5], p[6]],
                        )
                    })
                })
                .collect(),
            drives,
            checkpoint_hash: f.meta("checkpoint_hash")?.into(),
            model: serde_json::from_str(f.meta("model")?).map_err(|e| bad("model", &e))?,
            normalized: f.meta("normalized")? == "true",
            ground_axes: f.ground_axes()?,
            provenance: f.provenance()?,
        };
        Ok((map, f.identity()))
    }
}

/// A pose as the file stores it: translation and quaternion (x, y, z, w); NaN without.
fn pose_row(p: &Option<Pose>) -> [f64; 7] {
    match p {
        Some(p) => {
            let (t, q) = (p.translation(), p.quaternion_xyzw());
            [t[0], t[1], t[2], q[0], q[1], q[2], q[3]]
        }
        None => [f64::NAN; 7],
    }
}

/// A map file being written entry block by entry block ([`Map::stream_to`]); every tensor
/// is written in place, so nothing grows with the map.
pub struct MapStream {
    stream: TensorStream,
    path: std::path::PathBuf,
    dim: usize,
    drives: usize,
    rows: usize,
    pushed: usize,
    without_pose: usize,
}

impl MapStream {
    /// Appends entries of drive `drive` (an index into the header's drives): `vectors`
    /// [n, dim] of the frames `frames` with their `poses`.
    pub fn push(
        &mut self,
        drive: usize,
        vectors: &[f32],
        frames: &[i64],
        poses: &[Option<Pose>],
    ) -> Result<()> {
        assert_eq!(
            vectors.len(),
            frames.len() * self.dim,
            "one vector per frame"
        );
        assert_eq!(poses.len(), frames.len(), "one pose per frame");
        assert!(drive < self.drives, "a drive of the header");
        let n = frames.len();
        if self.pushed + n > self.rows {
            return Err(Error::invalid(
                &self.path,
                format!("more than the {} entries announced", self.rows),
            ));
        }
        refuse_non_finite(
            &self.path,
            vectors,
            self.dim,
            frames,
            "embedding holds NaN or infinity; nothing written",
        )?;
        let at = self.pushed;
        let pose: Vec<f64> = poses.iter().flat_map(pose_row).collect();
        self.stream
            .write_at("embeddings", at * self.dim, TensorData::F32(vectors))?;
        self.stream.write_at("frame", at, TensorData::I64(frames))?;
        self.stream
            .write_at("drive", at, TensorData::I64(&vec![drive as i64; n]))?;
        self.stream
            .write_at("pose", at * 7, TensorData::F64(&pose))?;
        self.pushed += n;
        self.without_pose += poses.iter().filter(|p| p.is_none()).count();
        Ok(())
    }

    /// Entries pushed so far without a pose.
    pub fn without_pose(&self) -> usize {
        self.without_pose
    }

    /// Renames the file into place; every announced entry must have come.
    pub fn commit(self) -> Result<()> {
        if self.pushed != self.rows {
            return Err(Error::invalid(
                &self.path,
                format!(
                    "{} of the {} entries announced came; nothing written",
                    self.pushed, self.rows
                ),
            ));
        }
        self.stream.commit()
    }
}

impl crate::shards::Sharded for Map {
    type Key = (usize, i64);
    fn rows(&self) -> usize {
        self.len()
    }
    fn mismatch(&self, first: &Self) -> Option<String> {
        [
            ("drives", self.drives != first.drives),
            ("checkpoint", self.checkpoint_hash != first.checkpoint_hash),
            ("dimension", self.dim != first.dim),
            ("model", self.model != first.model),
            ("normalisation", self.normalized != first.normalized),
            ("ground axes", self.ground_axes != first.ground_axes),
        ]
        .into_iter()
        .find(|(_, differs)| *differs)
        .map(|(what, _)| {
            format!("another map's {what} (shards of one map come from one checkpoint over the same drives)")
        })
    }
    fn append(&mut self, m: Self) {
        self.vectors.extend_from_slice(&m.vectors);
        self.frames.extend_from_slice(&m.frames);
        self.drive_of.extend_from_slice(&m.drive_of);
        self.poses.extend_from_slice(&m.poses);
    }
    fn key(&self, row: usize) -> (usize, i64) {
        (self.drive_of[row], self.frames[row])
    }
    fn describe(&self, row: usize) -> String {
        let drive = &self.drives[self.drive_of[row]].sequence;
        format!("frame {} of drive {drive}", self.frames[row])
    }
    fn reorder(&mut self, order: &[usize]) {
        self.vectors = gather_rows(&self.vectors, self.dim, order);
        self.frames = gather_rows(&self.frames, 1, order);
        self.drive_of = gather_rows(&self.drive_of, 1, order);
        self.poses = gather_rows(&self.poses, 1, order);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Map {
        let pose = Pose::from_translation_quaternion(
            [1.0, 2.0, 3.0],
            [0.0, 0.0, 0.382_683_432_365_089_8, 0.923_879_532_511_286_7],
        );
        Map {
            dim: 2,
            vectors: vec![1.0, 0.0, 0.0, 1.0, 0.6, 0.8],
            frames: vec![10, 11, 5],
            drive_of: vec![0, 0, 1],
            poses: vec![Some(pose), None, Some(pose)],
            drives: vec![
                MapDrive {
                    dataset: "kitti360".into(),
                    sequence: "0".into(),
                    frames_blake3: "a".into(),
                },
                MapDrive {
                    dataset: "kitti360".into(),
                    sequence: "2".into(),
                    frames_blake3: "b".into(),
                },
            ],
            checkpoint_hash: "ck".into(),
            model: serde_json::json!({"arch": "vit_nano"}),
            normalized: true,
            ground_axes: [0, 1],
            provenance: Provenance::new("test", "0", serde_json::json!({})),
        }
    }

    #[test]
    fn round_trip_keeps_full_poses_and_drives() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.map.safetensors");
        let m = sample();
        m.write(&p).unwrap();
        let back = Map::read(&p).unwrap();
        assert_eq!(back.frames, m.frames);
        assert_eq!(back.drive_of, vec![0, 0, 1]);
        assert_eq!(back.drives[1].sequence, "2");
        assert!(back.poses[1].is_none());
        // 45 degrees about z: the rotation comes back, not only the position.
        let (a, b) = (m.poses[0].unwrap(), back.poses[0].unwrap());
        for (x, y) in a.rows.iter().zip(&b.rows) {
            assert!((x - y).abs() < 1e-12, "{:?} vs {:?}", a.rows, b.rows);
        }
        assert!((b.rows[0] - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-12);
        // Read without its vectors: the same map but for them, and the file's identity.
        let (entries, identity) = Map::read_entries(&p).unwrap();
        assert_eq!(
            entries,
            Map {
                vectors: Vec::new(),
                ..back
            }
        );
        assert_eq!(entries.dim, m.dim);
        let f = TensorFile::open(&p, MAP_FORMAT).unwrap();
        assert_eq!(identity, f.identity());
    }

    #[test]
    fn empty_and_broken_maps_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.map.safetensors");
        let mut empty = sample();
        (empty.vectors, empty.frames, empty.drive_of, empty.poses) =
            (vec![], vec![], vec![], vec![]);
        assert!(empty
            .write(&p)
            .unwrap_err()
            .to_string()
            .contains("at least one entry"));
        let mut bad = sample();
        bad.drive_of[2] = 5;
        bad.write(&p).unwrap();
        assert!(Map::read(&p).unwrap_err().to_string().contains("drive"));
    }

    #[test]
    fn a_streamed_map_is_the_written_one_byte_for_byte() {
        let dir = tempfile::tempdir().unwrap();
        let m = sample();
        let whole = dir.path().join("whole.map.safetensors");
        m.write(&whole).unwrap();
        // Drive 0's two entries in one push, drive 1's in another.
        let streamed = dir.path().join("streamed.map.safetensors");
        let mut s = m.stream_to(&streamed, 3).unwrap();
        s.push(0, &m.vectors[..4], &m.frames[..2], &m.poses[..2])
            .unwrap();
        assert!(!streamed.exists(), "visible before its last entry");
        s.push(1, &m.vectors[4..], &m.frames[2..], &m.poses[2..])
            .unwrap();
        assert_eq!(s.without_pose(), 1);
        s.commit().unwrap();
        assert_eq!(
            std::fs::read(&streamed).unwrap(),
            std::fs::read(&whole).unwrap()
        );
        // Fewer entries than announced, more, or a NaN: an error naming the file, nothing
        // written.
        let short = dir.path().join("short.map.safetensors");
        let mut s = m.stream_to(&short, 3).unwrap();
        s.push(0, &m.vectors[..2], &m.frames[..1], &m.poses[..1])
            .unwrap();
        let err = s.commit().unwrap_err().to_string();
        assert!(
            err.contains("short.map.safetensors") && err.contains("1 of the 3 entries"),
            "{err}"
        );
        let mut s = m.stream_to(&short, 1).unwrap();
        let err = s
            .push(0, &m.vectors[..4], &m.frames[..2], &m.poses[..2])
            .unwrap_err();
        assert!(err.to_string().contains("more than the 1 entries"), "{err}");
        let mut s = m.stream_to(&short, 1).unwrap();
        let err = s
            .push(0, &[f32::NAN, 0.0], &m.frames[..1], &m.poses[..1])
            .unwrap_err();
        assert!(err.to_string().contains("frame 10"), "{err}");
        drop(s);
        assert!(m.stream_to(&short, 0).is_err(), "an empty map");
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left.len(), 2, "{left:?}");
    }

    #[test]
    fn shards_merge_back_into_the_map_in_drive_and_frame_order() {
        let m = sample();
        // Shard 0/2 and 1/2 by frame number: frames 10 (drive 0) and 5 (drive 1) go to
        // one shard... and 11 (drive 0) to the other. Given in the other order.
        let pick = |keep: &dyn Fn(i64) -> bool| {
            let rows: Vec<usize> = (0..m.len()).filter(|&i| keep(m.frames[i])).collect();
            let mut s = m.clone();
            s.vectors = rows
                .iter()
                .flat_map(|&i| m.vectors[i * 2..i * 2 + 2].to_vec())
                .collect();
            s.frames = rows.iter().map(|&i| m.frames[i]).collect();
            s.drive_of = rows.iter().map(|&i| m.drive_of[i]).collect();
            s.poses = rows.iter().map(|&i| m.poses[i]).collect();
            s
        };
        let (even, odd) = (pick(&|f| f % 2 == 0), pick(&|f| f % 2 == 1));
        assert_eq!(
            (even.frames.clone(), odd.frames.clone()),
            (vec![10], vec![11, 5])
        );
        let mut merged =
            Map::merge(vec![("odd".into(), odd.clone()), ("even".into(), even)]).unwrap();
        assert_eq!(merged.provenance.parameters["merged_shards"], 2);
        merged.provenance = m.provenance.clone();
        assert_eq!(merged, m);
        // Overlapping shards, or a shard of another map, are refused.
        let err = Map::merge(vec![("a".into(), odd.clone()), ("b".into(), odd.clone())])
            .unwrap_err()
            .to_string();
        assert!(err.contains("frame 11 of drive 0 appears twice"), "{err}");
        let mut other = odd.clone();
        other.checkpoint_hash = "another".into();
        let err = Map::merge(vec![("a".into(), odd), ("b.map".into(), other)])
            .unwrap_err()
            .to_string();
        assert!(err.contains("b.map") && err.contains("checkpoint"), "{err}");
    }
}
