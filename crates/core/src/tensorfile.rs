//! Small safetensors helpers shared by the embeddings and top-K formats: typed tensors
//! in, typed vectors out, shapes checked, format tag in the header metadata.

use crate::atomic::AtomicFile;
use crate::error::{read_file, Error, Result};
use crate::format::FormatTag;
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
        }
    }
    fn len(&self) -> usize {
        match self {
            TensorData::F32(v) => v.len(),
            TensorData::F64(v) => v.len(),
            TensorData::I64(v) => v.len(),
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

/// A safetensors file read whole, its format checked.
pub struct TensorFile {
    pub path: PathBuf,
    bytes: Vec<u8>,
    pub metadata: HashMap<String, String>,
}

impl TensorFile {
    pub fn open(path: &Path, tag: FormatTag) -> Result<Self> {
        let bytes = read_file(path)?;
        let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| Error::Format {
            path: path.to_path_buf(),
            expected: format!("a safetensors file ({tag})"),
            found: format!("unreadable header: {e}"),
        })?;
        let metadata = header.metadata().clone().unwrap_or_default();
        let get = |k: &str| metadata.get(k).map(String::as_str).unwrap_or("none");
        tag.check(path, get("format"), get("version"))?;
        SafeTensors::deserialize(&bytes)
            .map_err(|e| Error::invalid(path, format!("safetensors: {e}")))?;
        Ok(Self {
            path: path.to_path_buf(),
            bytes,
            metadata,
        })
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

    fn view(&self, name: &str, dtype: Dtype) -> Result<(Vec<usize>, Vec<u8>)> {
        let st = SafeTensors::deserialize(&self.bytes).expect("checked at open");
        let t = st
            .tensor(name)
            .map_err(|_| Error::invalid(&self.path, format!("no tensor '{name}'")))?;
        if t.dtype() != dtype {
            return Err(Error::invalid(
                &self.path,
                format!("tensor '{name}' is {:?}, expected {dtype:?}", t.dtype()),
            ));
        }
        Ok((t.shape().to_vec(), t.data().to_vec()))
    }

    pub fn f32(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>)> {
        let (s, b) = self.view(name, Dtype::F32)?;
        Ok((
            s,
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect(),
        ))
    }
    pub fn f64(&self, name: &str) -> Result<(Vec<usize>, Vec<f64>)> {
        let (s, b) = self.view(name, Dtype::F64)?;
        Ok((
            s,
            b.chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect(),
        ))
    }
    pub fn i64(&self, name: &str) -> Result<(Vec<usize>, Vec<i64>)> {
        let (s, b) = self.view(name, Dtype::I64)?;
        Ok((
            s,
            b.chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect(),
        ))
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
}
