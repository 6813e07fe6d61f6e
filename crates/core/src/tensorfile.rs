//! Small safetensors helpers shared by the embeddings and top-K formats: typed tensors
//! in, typed vectors out, shapes checked, format tag in the header metadata.

use crate::format::FormatTag;
use liploc_io::atomic::AtomicFile;
use liploc_io::error::{Error, Result};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::borrow::Cow;
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// One tensor to write.
pub enum TensorData<'a> {
    F32(&'a [f32]),
    F64(&'a [f64]),
    I64(&'a [i64]),
    /// IEEE half floats as their bits.
    F16(&'a [u16]),
}

impl TensorData<'_> {
    /// The little-endian bytes safetensors stores: the data itself where the machine is
    /// little-endian (no copy of a large output), converted elsewhere.
    fn bytes(&self) -> (Dtype, Cow<'_, [u8]>) {
        fn le<T: Copy, const N: usize>(v: &[T], to_le: fn(T) -> [u8; N]) -> Cow<'_, [u8]> {
            if cfg!(target_endian = "little") {
                // SAFETY: f32, f64 and i64 have no padding and every byte pattern of the
                // slice is readable as u8; the view borrows `v` for its lifetime.
                Cow::Borrowed(unsafe {
                    std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), std::mem::size_of_val(v))
                })
            } else {
                Cow::Owned(v.iter().flat_map(|&x| to_le(x)).collect())
            }
        }
        match self {
            TensorData::F32(v) => (Dtype::F32, le(v, f32::to_le_bytes)),
            TensorData::F64(v) => (Dtype::F64, le(v, f64::to_le_bytes)),
            TensorData::I64(v) => (Dtype::I64, le(v, i64::to_le_bytes)),
            TensorData::F16(v) => (Dtype::F16, le(v, u16::to_le_bytes)),
        }
    }
    fn len(&self) -> usize {
        match self {
            TensorData::F32(v) => v.len(),
            TensorData::F64(v) => v.len(),
            TensorData::I64(v) => v.len(),
            TensorData::F16(v) => v.len(),
        }
    }
}

/// Write named tensors with `format` and `version` (plus `metadata`) in the header.
pub fn write_tensor_file(
    path: &Path,
    tag: FormatTag,
    tensors: Vec<(&str, Vec<usize>, TensorData<'_>)>,
    mut metadata: HashMap<String, String>,
) -> Result<()> {
    metadata.insert("format".into(), tag.name.into());
    metadata.insert("version".into(), tag.version.to_string());
    let mut owned = Vec::new();
    for (name, shape, data) in &tensors {
        assert_eq!(
            shape.iter().product::<usize>(),
            data.len(),
            "tensor {name}: shape and data disagree"
        );
        let (dtype, bytes) = data.bytes();
        owned.push((name.to_string(), dtype, shape.clone(), bytes));
    }
    let views: Vec<(String, TensorView<'_>)> = owned
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                TensorView::new(*d, s.clone(), b.as_ref()).expect("consistent tensor"),
            )
        })
        .collect();
    let bytes = safetensors::serialize(views, Some(metadata))
        .map_err(|e| Error::invalid(path, format!("safetensors: {e}")))?;
    // Header and data written apart: a large output is not copied once more.
    let (header, data) = canonical_parts(&bytes).expect("the serialiser's own output");
    let mut file = AtomicFile::create(path)?;
    file.write_all(&header)
        .and_then(|()| file.write_all(&bytes[data..]))
        .map_err(|e| Error::io(path, e))?;
    file.commit()
}

/// Bytes of one element (the formats here hold whole-byte types only).
fn byte_size(d: Dtype) -> usize {
    d.bitsize() / 8
}

/// A tensor file written as its data comes, for outputs too large to hold: the shapes are
/// known in advance, so the header (the bytes [`write_tensor_file`] would write for the
/// same tensors) goes first, each tensor's data is written at its place as it is made,
/// and the file is renamed into place once every byte is there.
pub struct TensorStream {
    file: AtomicFile,
    /// Per tensor: dtype, byte offset in the file, byte length, bytes written.
    tensors: HashMap<String, (Dtype, u64, usize, usize)>,
}

impl TensorStream {
    pub fn create(
        path: &Path,
        tag: FormatTag,
        tensors: &[(&str, Vec<usize>, Dtype)],
        mut metadata: HashMap<String, String>,
    ) -> Result<Self> {
        metadata.insert("format".into(), tag.name.into());
        metadata.insert("version".into(), tag.version.to_string());
        // The data section's order is the serialiser's: taken from a file of one element
        // per tensor, so the layout is the one write_tensor_file gives.
        let one: Vec<Vec<u8>> = tensors
            .iter()
            .map(|(_, _, d)| vec![0u8; byte_size(*d)])
            .collect();
        let views: Vec<(String, TensorView<'_>)> = tensors
            .iter()
            .zip(&one)
            .map(|((n, _, d), b)| {
                (
                    n.to_string(),
                    TensorView::new(*d, vec![1], b).expect("one element"),
                )
            })
            .collect();
        let sample = safetensors::serialize(views, None)
            .map_err(|e| Error::invalid(path, format!("safetensors: {e}")))?;
        let order = SafeTensors::deserialize(&sample).expect("the serialiser's own output");
        let mut names: Vec<(usize, &str)> = order
            .tensors()
            .into_iter()
            .map(|(n, v)| {
                (
                    v.data().as_ptr() as usize,
                    tensors.iter().find(|t| t.0 == n).expect("ours").0,
                )
            })
            .collect();
        names.sort();
        let mut header = serde_json::Map::new();
        let mut placed = HashMap::new();
        let mut offset = 0usize;
        for (_, name) in names {
            let (_, shape, dtype) = tensors.iter().find(|t| t.0 == name).expect("ours");
            let len = shape.iter().product::<usize>() * byte_size(*dtype);
            header.insert(
                name.to_string(),
                serde_json::json!({"dtype": dtype, "shape": shape, "data_offsets": [offset, offset + len]}),
            );
            placed.insert(name.to_string(), (*dtype, offset as u64, len, 0));
            offset += len;
        }
        header.insert(
            "__metadata__".into(),
            serde_json::to_value(&metadata).expect("strings"),
        );
        let json = serde_json::to_vec(&serde_json::Value::Object(header)).expect("JSON serialises");
        let mut framed = (json.len() as u64).to_le_bytes().to_vec();
        framed.extend(json);
        let (head, _) = canonical_parts(&framed).expect("a header we made");
        let mut file = AtomicFile::create(path)?;
        file.write_all(&head).map_err(|e| Error::io(path, e))?;
        for (_, start, _, _) in placed.values_mut() {
            *start += head.len() as u64;
        }
        Ok(TensorStream {
            file,
            tensors: placed,
        })
    }

    /// Writes `data` into tensor `name` from element `at` on.
    pub fn write_at(&mut self, name: &str, at: usize, data: TensorData<'_>) -> Result<()> {
        use std::io::{Seek, SeekFrom};
        let path = self.file.target().to_path_buf();
        let (dtype, start, len, written) =
            self.tensors.get_mut(name).expect("a tensor of the file");
        let (d, bytes) = data.bytes();
        assert_eq!(d, *dtype, "tensor {name}: dtype");
        let from = at * byte_size(*dtype);
        assert!(
            from + bytes.len() <= *len,
            "tensor {name}: data past its end"
        );
        *written += bytes.len();
        let w = self.file.writer();
        w.seek(SeekFrom::Start(*start + from as u64))
            .and_then(|_| w.write_all(&bytes))
            .map_err(|e| Error::io(&path, e))
    }

    /// Renames the file into place; every byte of every tensor must have been written.
    pub fn commit(self) -> Result<()> {
        for (name, (_, _, len, written)) in &self.tensors {
            if written != len {
                return Err(Error::invalid(
                    self.file.target(),
                    format!("tensor {name}: {written} of {len} bytes written; nothing kept"),
                ));
            }
        }
        self.file.commit()
    }
}

/// The same safetensors bytes with the JSON header's keys sorted: the serialiser writes
/// its metadata map in a per-process random order, and liploc's outputs are byte for byte
/// the same for the same inputs. Tensor offsets are relative to the data section, so the
/// header may be rewritten.
pub fn canonical_header(bytes: Vec<u8>) -> Vec<u8> {
    match canonical_parts(&bytes) {
        Some((header, data)) => {
            let mut out = Vec::with_capacity(header.len() + bytes.len() - data);
            out.extend(header);
            out.extend(&bytes[data..]);
            out
        }
        None => bytes,
    }
}

/// The sorted header (with its length prefix) and where the data section of `bytes`
/// starts; `None` when `bytes` is not a safetensors file.
fn canonical_parts(bytes: &[u8]) -> Option<(Vec<u8>, usize)> {
    fn sorted(v: serde_json::Value) -> serde_json::Value {
        match v {
            serde_json::Value::Object(m) => {
                let mut entries: Vec<(String, serde_json::Value)> = m.into_iter().collect();
                entries.sort_by(|a, b| a.0.cmp(&b.0));
                serde_json::Value::Object(
                    entries.into_iter().map(|(k, v)| (k, sorted(v))).collect(),
                )
            }
            other => other,
        }
    }
    let len = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize)?;
    let header = serde_json::from_slice::<serde_json::Value>(bytes.get(8..8 + len)?).ok()?;
    let mut json = serde_json::to_vec(&sorted(header)).expect("JSON serialises");
    // The header is padded with spaces to 8 bytes, as the format asks.
    while !json.len().is_multiple_of(8) {
        json.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + json.len());
    out.extend((json.len() as u64).to_le_bytes());
    out.extend(json);
    Some((out, 8 + len))
}

/// A safetensors file, its format checked, read through a memory map: each tensor is
/// decoded straight from the file's pages, which are handed back once decoded, so reading
/// costs the decoded vectors and nothing beside them.
pub struct TensorFile {
    pub path: PathBuf,
    data: memmap2::Mmap,
    pub metadata: HashMap<String, String>,
}

impl TensorFile {
    pub fn open(path: &Path, tag: FormatTag) -> Result<Self> {
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        // SAFETY: opened read-only; liploc never changes a tensor file in place (writers
        // rename a new file over it), so the mapping stays valid while it is read.
        let data = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
        let (_, header) = SafeTensors::read_metadata(&data).map_err(|e| Error::Format {
            path: path.to_path_buf(),
            expected: format!("a safetensors file ({tag})"),
            found: format!("unreadable header: {e}"),
        })?;
        let metadata = header.metadata().clone().unwrap_or_default();
        let get = |k: &str| metadata.get(k).map(String::as_str).unwrap_or("none");
        tag.check(path, get("format"), get("version"))?;
        SafeTensors::deserialize(&data)
            .map_err(|e| Error::invalid(path, format!("safetensors: {e}")))?;
        Ok(Self {
            path: path.to_path_buf(),
            data,
            metadata,
        })
    }

    /// What names this file's content without reading all of its data: its length and
    /// the blake3 of its header (format, shapes, provenance with the input hashes) and of
    /// a sample of its data (4 KiB at every MiB, and the last 4 KiB). A derived artifact
    /// (a saved search index) records it to tell whether it still belongs to the file;
    /// reading it costs a few milliseconds where hashing a large map would take seconds.
    pub fn identity(&self) -> String {
        const SAMPLE: usize = 4096;
        const STRIDE: usize = 1 << 20;
        let len = u64::from_le_bytes(self.data[..8].try_into().expect("checked at open"));
        let mut hasher = blake3::Hasher::new();
        hasher.update(&self.data[..8 + len as usize]);
        let n = self.data.len();
        for at in (0..n).step_by(STRIDE).chain([n.saturating_sub(SAMPLE)]) {
            hasher.update(&self.data[at..(at + SAMPLE).min(n)]);
        }
        format!(
            "{n} bytes, blake3 of header and sampled data {}",
            hasher.finalize().to_hex()
        )
    }

    pub fn meta(&self, key: &str) -> Result<&str> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| Error::invalid(&self.path, format!("header metadata has no '{key}'")))
    }

    /// The `ground_axes` entry (`a,b`, each 0..=2).
    pub fn ground_axes(&self) -> Result<[usize; 2]> {
        let axes: Vec<usize> = self
            .meta("ground_axes")?
            .split(',')
            .filter_map(|s| s.parse().ok())
            .collect();
        match axes[..] {
            [a, b] if a <= 2 && b <= 2 => Ok([a, b]),
            _ => Err(Error::invalid(&self.path, "bad ground_axes")),
        }
    }

    /// The `provenance` entry.
    pub fn provenance(&self) -> Result<crate::provenance::Provenance> {
        serde_json::from_str(self.meta("provenance")?)
            .map_err(|e| Error::invalid(&self.path, format!("bad provenance: {e}")))
    }

    /// Tensor `name`, checked to be `dtype`.
    fn view(&self, name: &str, dtype: Dtype) -> Result<TensorView<'_>> {
        let st = SafeTensors::deserialize(&self.data).expect("checked at open");
        let t = st
            .tensor(name)
            .map_err(|_| Error::invalid(&self.path, format!("no tensor '{name}'")))?;
        if t.dtype() != dtype {
            return Err(Error::invalid(
                &self.path,
                format!("tensor '{name}' is {:?}, expected {dtype:?}", t.dtype()),
            ));
        }
        Ok(t)
    }

    /// Tensor `name`'s shape and its elements decoded by `decode` from N-byte words.
    fn decoded<T, const N: usize>(
        &self,
        name: &str,
        dtype: Dtype,
        decode: fn([u8; N]) -> T,
    ) -> Result<(Vec<usize>, Vec<T>)> {
        let t = self.view(name, dtype)?;
        // Decoded a block at a time, each block's pages handed back to the page cache once
        // decoded, so that the file's pages and the vectors are never resident together
        // (best effort: a kernel that refuses only keeps them resident).
        const BLOCK: usize = 1 << 20; // a multiple of every element size
        let page = 4096;
        let base = self.data.as_ptr() as usize;
        let bytes = t.data();
        let mut values = Vec::with_capacity(bytes.len() / N);
        let mut released = (bytes.as_ptr() as usize - base) / page * page;
        let mut release = |upto: usize| {
            let upto = upto.min(self.data.len());
            if upto > released {
                // SAFETY: a read-only view of a file nobody writes in place (see `open`);
                // dropped pages read back the same bytes if touched again, and `values`
                // owns its copy of everything before `upto`.
                let _ = unsafe {
                    self.data.unchecked_advise_range(
                        memmap2::UncheckedAdvice::DontNeed,
                        released,
                        upto - released,
                    )
                };
                released = upto;
            }
        };
        for block in bytes.chunks(BLOCK) {
            values.extend(
                block
                    .chunks_exact(N)
                    .map(|c| decode(c.try_into().expect("N bytes"))),
            );
            // Pages wholly before the block's end.
            release((block.as_ptr() as usize - base + block.len()) / page * page);
        }
        release((bytes.as_ptr() as usize - base + bytes.len()).div_ceil(page) * page);
        Ok((t.shape().to_vec(), values))
    }

    pub fn f32(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>)> {
        self.decoded(name, Dtype::F32, f32::from_le_bytes)
    }
    pub fn f64(&self, name: &str) -> Result<(Vec<usize>, Vec<f64>)> {
        self.decoded(name, Dtype::F64, f64::from_le_bytes)
    }
    pub fn i64(&self, name: &str) -> Result<(Vec<usize>, Vec<i64>)> {
        self.decoded(name, Dtype::I64, i64::from_le_bytes)
    }

    /// Tensor `name`'s shape and where its bytes lie in the file, checked to be `dtype`
    /// and aligned for it (the header is padded to 8 bytes and the serialiser orders
    /// tensors by alignment, so liploc's own files always are).
    pub fn span(&self, name: &str, dtype: Dtype) -> Result<(Vec<usize>, std::ops::Range<usize>)> {
        let t = self.view(name, dtype)?;
        let start = t.data().as_ptr() as usize - self.data.as_ptr() as usize;
        if !start.is_multiple_of(byte_size(dtype)) || cfg!(not(target_endian = "little")) {
            return Err(Error::invalid(
                &self.path,
                format!("tensor '{name}' cannot be read in place (misaligned)"),
            ));
        }
        Ok((t.shape().to_vec(), start..start + t.data().len()))
    }

    /// The file's bytes in `span` as f32 values, read in place: only the pages touched
    /// become resident.
    pub fn f32_at(&self, span: &std::ops::Range<usize>) -> &[f32] {
        // SAFETY: `span` came from `span` (aligned, whole f32 words, little-endian
        // machine); the mapping is read-only and lives as long as `self`.
        let (pre, v, post) = unsafe { self.data[span.clone()].align_to::<f32>() };
        assert!(pre.is_empty() && post.is_empty(), "checked by span");
        v
    }

    /// As [`Self::f32_at`], for 16-bit words (half floats as bits).
    pub fn u16_at(&self, span: &std::ops::Range<usize>) -> &[u16] {
        // SAFETY: as f32_at.
        let (pre, v, post) = unsafe { self.data[span.clone()].align_to::<u16>() };
        assert!(pre.is_empty() && post.is_empty(), "checked by span");
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn headers_are_canonical_whatever_the_map_order() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str| {
            let meta: HashMap<String, String> = (0..20)
                .map(|i| (format!("key{i}"), format!("v{i}")))
                .collect();
            let p = dir.path().join(name);
            write_tensor_file(
                &p,
                FormatTag::new("t", 1),
                vec![("x", vec![2], TensorData::F32(&[1.0, 2.0]))],
                meta,
            )
            .unwrap();
            std::fs::read(p).unwrap()
        };
        // Twenty keys: two maps of them iterate alike only by chance without sorting.
        let (a, b) = (write("a"), write("b"));
        assert_eq!(a, b);
        let st = safetensors::SafeTensors::deserialize(&a).unwrap();
        assert_eq!(st.tensor("x").unwrap().data().len(), 8);
        let (_, meta) = safetensors::SafeTensors::read_metadata(&a).unwrap();
        assert_eq!(meta.metadata().as_ref().unwrap()["key7"], "v7");
    }

    #[test]
    fn the_identity_follows_the_header_and_the_sampled_data() {
        let dir = tempfile::tempdir().unwrap();
        let tag = FormatTag::new("t", 1);
        let write = |name: &str, meta: &str, values: &[f32]| {
            let p = dir.path().join(name);
            let m = HashMap::from([("k".to_string(), meta.to_string())]);
            write_tensor_file(
                &p,
                tag,
                vec![("x", vec![values.len()], TensorData::F32(values))],
                m,
            )
            .unwrap();
            TensorFile::open(&p, tag).unwrap().identity()
        };
        // 600 000 floats (2.4 MB): samples at 0, 1 and 2 MiB and the last 4 KiB.
        let v: Vec<f32> = (0..600_000).map(|i| i as f32).collect();
        let base = write("a", "one", &v);
        assert_eq!(base, write("b", "one", &v), "same bytes, same identity");
        assert!(base.starts_with(&format!(
            "{} bytes",
            std::fs::metadata(dir.path().join("a")).unwrap().len()
        )));
        assert_ne!(base, write("c", "two", &v), "header differs");
        let mut last = v.clone();
        *last.last_mut().unwrap() = -1.0;
        assert_ne!(base, write("d", "one", &last), "the last page differs");
        // A float at byte ~1 MiB + 100 of the data (inside the sample at 1 MiB).
        let mut mid = v.clone();
        mid[(1 << 18) + 25] = -1.0;
        assert_ne!(base, write("e", "one", &mid), "a sampled page differs");
    }

    #[test]
    fn tensors_of_many_blocks_read_back_exactly_and_twice() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("big.safetensors");
        let tag = FormatTag::new("t", 1);
        // 300 001 floats (1.2 MB: two decoding blocks and a partial one, not page-sized),
        // beside an odd number of f64 and i64 values.
        let f: Vec<f32> = (0..300_001).map(|i| i as f32 * 0.5 - 7.0).collect();
        let d: Vec<f64> = (0..1_001).map(|i| (i as f64).sqrt()).collect();
        let n: Vec<i64> = (0..777).map(|i| i * i - 5_000).collect();
        write_tensor_file(
            &p,
            tag,
            vec![
                ("f", vec![f.len()], TensorData::F32(&f)),
                ("d", vec![7, 143], TensorData::F64(&d)),
                ("n", vec![n.len()], TensorData::I64(&n)),
            ],
            HashMap::new(),
        )
        .unwrap();
        let file = TensorFile::open(&p, tag).unwrap();
        for _ in 0..2 {
            // The second read finds the pages the first handed back.
            assert_eq!(file.f32("f").unwrap(), (vec![300_001], f.clone()));
            assert_eq!(file.f64("d").unwrap(), (vec![7, 143], d.clone()));
            assert_eq!(file.i64("n").unwrap(), (vec![777], n.clone()));
        }
        let err = file.f64("f").unwrap_err().to_string();
        assert!(
            err.contains("big.safetensors") && err.contains("F32"),
            "{err}"
        );
        assert!(file.f32("none").is_err());
    }
}
