//! Small safetensors helpers shared by the embeddings and top-K formats: typed tensors
//! in, typed vectors out, shapes checked, format tag in the header metadata.

use crate::atomic::write_atomic;
use crate::error::{read_file, Error, Result};
use crate::format::FormatTag;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// One tensor to write.
pub enum TensorData<'a> {
    F32(&'a [f32]),
    F64(&'a [f64]),
    I64(&'a [i64]),
}

impl TensorData<'_> {
    fn bytes(&self) -> (Dtype, Vec<u8>) {
        match self {
            TensorData::F32(v) => (Dtype::F32, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            TensorData::F64(v) => (Dtype::F64, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            TensorData::I64(v) => (Dtype::I64, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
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
                TensorView::new(*d, s.clone(), b).expect("consistent tensor"),
            )
        })
        .collect();
    let bytes = safetensors::serialize(views, Some(metadata))
        .map_err(|e| Error::invalid(path, format!("safetensors: {e}")))?;
    write_atomic(path, &bytes)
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
