//! liploc-pth: tensors from PyTorch checkpoints, read without Python.
//!
//! `torch.save` (PyTorch >= 1.6) writes a zip archive: `<name>/data.pkl` is a pickle of
//! the saved object in which each tensor refers, by a persistent id, to the raw
//! little-endian entry `<name>/data/<key>`. This crate runs the pickle far enough to find
//! the state dict (a plain one, or one under `state_dict` / `model` / ..., as training
//! scripts save them), and copies each floating-point tensor out as f32, honouring
//! storage offsets and strides. Nothing in the file is executed. [`write_state_dict`]
//! writes the same format, for `torch.load` on the PyTorch side.
//!
//! Ours rather than burn-store's `PytorchStore` or the `pytorch-reader` crate: both read
//! only, and liploc-export must write `.pth` files that `torch.load(weights_only=True)`
//! accepts; the reader stays beside the writer so each tests the other, with no further
//! dependency in the build.

pub mod pickle;
pub mod write;

use std::io::Read;

pub use pickle::DType;
use pickle::{unpickle, TensorRef, Value};
pub use write::{write_state_dict, Entry, Values};

#[derive(Debug, thiserror::Error)]
pub enum PthError {
    #[error("not a PyTorch zip checkpoint: {0}")]
    NotZip(String),
    #[error(
        "written by torch.save before PyTorch 1.6 (legacy format); load and save it again \
         with a newer PyTorch, or convert it to safetensors"
    )]
    Legacy,
    #[error("archive entry {entry}: {message}")]
    Entry { entry: String, message: String },
    #[error("{0}")]
    Content(String),
}

/// One floating-point tensor of the checkpoint, converted to f32 in row-major order.
#[derive(Debug, Clone, PartialEq)]
pub struct PthTensor {
    pub shape: Vec<usize>,
    /// The element type in the file.
    pub dtype: DType,
    pub data: Vec<f32>,
}

/// The state dict of a checkpoint.
#[derive(Debug, Default)]
pub struct StateDict {
    /// Floating-point tensors by key, in file order.
    pub tensors: Vec<(String, PthTensor)>,
    /// Integer / bool tensors (e.g. BatchNorm's `num_batches_tracked`), which carry no weights.
    pub skipped: Vec<String>,
    /// Where the dict was found: "" for the top level, else the wrapper key.
    pub wrapper: String,
}

/// Keys under which training scripts commonly nest the state dict.
const WRAPPERS: [&str; 5] = [
    "state_dict",
    "model",
    "model_state_dict",
    "state_dict_ema",
    "net",
];

/// Legacy (pre-1.6) `torch.save` files start with a pickled magic number.
const LEGACY_MAGIC: [u8; 4] = [0x80, 0x02, 0x8a, 0x0a];

/// Does `bytes` look like a `torch.save` file (zip or legacy)?
pub fn is_pth(bytes: &[u8]) -> bool {
    bytes.starts_with(b"PK\x03\x04") || bytes.starts_with(&LEGACY_MAGIC)
}

pub fn read_state_dict(bytes: &[u8]) -> Result<StateDict, PthError> {
    if bytes.starts_with(&LEGACY_MAGIC) {
        return Err(PthError::Legacy);
    }
    let mut archive = zip::ZipArchive::new(std::io::Cursor::new(bytes))
        .map_err(|e| PthError::NotZip(e.to_string()))?;
    let pkl_name = archive
        .file_names()
        .find(|n| n.ends_with("data.pkl") && n.matches('/').count() <= 1)
        .map(str::to_string)
        .ok_or_else(|| PthError::NotZip("the archive has no data.pkl".into()))?;
    let prefix = pkl_name.trim_end_matches("data.pkl").to_string();

    let entry_bytes = |archive: &mut zip::ZipArchive<_>, name: &str| {
        let mut f = archive.by_name(name).map_err(|e| PthError::Entry {
            entry: name.to_string(),
            message: e.to_string(),
        })?;
        let mut out = Vec::with_capacity(f.size() as usize);
        f.read_to_end(&mut out).map_err(|e| PthError::Entry {
            entry: name.to_string(),
            message: e.to_string(),
        })?;
        Ok::<_, PthError>(out)
    };

    let byteorder = format!("{prefix}byteorder");
    if archive.file_names().any(|n| n == byteorder) {
        let order = entry_bytes(&mut archive, &byteorder)?;
        if order.trim_ascii() != b"little" {
            return Err(PthError::Content(format!(
                "byte order '{}' is not supported (only little-endian)",
                String::from_utf8_lossy(&order).trim()
            )));
        }
    }

    let pkl = entry_bytes(&mut archive, &pkl_name)?;
    let root = unpickle(&pkl).map_err(|message| PthError::Entry {
        entry: pkl_name.clone(),
        message,
    })?;
    let (wrapper, dict) = find_state_dict(root)?;

    let mut out = StateDict {
        wrapper,
        ..StateDict::default()
    };
    let mut storages: std::collections::HashMap<String, Vec<u8>> = Default::default();
    for (key, value) in dict {
        let Value::Str(key) = key else {
            return Err(PthError::Content(format!(
                "state dict key {} is not a string",
                key.describe()
            )));
        };
        let Value::Tensor(t) = value else {
            return Err(PthError::Content(format!(
                "state dict entry '{key}' is {}, not a tensor",
                value.describe()
            )));
        };
        if !t.storage.dtype.is_float() {
            out.skipped.push(key);
            continue;
        }
        let entry = format!("{prefix}data/{}", t.storage.key);
        if !storages.contains_key(&entry) {
            let raw = entry_bytes(&mut archive, &entry)?;
            storages.insert(entry.clone(), raw);
        }
        let raw = &storages[&entry];
        let data = gather(&t, raw).map_err(|message| PthError::Entry {
            entry: entry.clone(),
            message: format!("tensor '{key}': {message}"),
        })?;
        out.tensors.push((
            key,
            PthTensor {
                shape: t.shape.clone(),
                dtype: t.storage.dtype,
                data,
            },
        ));
    }
    Ok(out)
}

type Pairs = Vec<(Value, Value)>;

fn find_state_dict(root: Value) -> Result<(String, Pairs), PthError> {
    let Value::Dict(pairs) = root else {
        return Err(PthError::Content(format!(
            "the checkpoint holds {}, not a state dict; save model.state_dict() instead",
            root.describe()
        )));
    };
    let holds_tensors = |p: &Pairs| p.iter().any(|(_, v)| matches!(v, Value::Tensor(_)));
    if holds_tensors(&pairs) || pairs.is_empty() {
        return Ok((String::new(), pairs));
    }
    for name in WRAPPERS {
        let found = pairs.iter().find(|(k, v)| {
            *k == Value::Str(name.into()) && matches!(v, Value::Dict(d) if holds_tensors(d))
        });
        if let Some((_, Value::Dict(d))) = found {
            return Ok((name.to_string(), d.clone()));
        }
    }
    let keys: Vec<String> = pairs.iter().take(8).map(|(k, _)| k.describe()).collect();
    Err(PthError::Content(format!(
        "no state dict found: the top-level keys are {} (looked for tensors there and under {})",
        keys.join(", "),
        WRAPPERS.join(" / ")
    )))
}

/// Copy a strided view out of its storage bytes as row-major f32.
fn gather(t: &TensorRef, raw: &[u8]) -> Result<Vec<f32>, String> {
    let size = t.storage.dtype.size();
    if raw.len() != t.storage.numel * size {
        return Err(format!(
            "storage holds {} bytes, expected {} elements of {size} bytes",
            raw.len(),
            t.storage.numel
        ));
    }
    let count: usize = t.shape.iter().product();
    if count > 0 {
        let last = t.offset
            + t.shape
                .iter()
                .zip(&t.stride)
                .map(|(&n, &s)| (n - 1) * s)
                .sum::<usize>();
        if last >= t.storage.numel {
            return Err(format!(
                "view (offset {}, size {:?}, stride {:?}) reaches past the storage's {} elements",
                t.offset, t.shape, t.stride, t.storage.numel
            ));
        }
    }
    let read = |i: usize| -> f32 {
        let b = &raw[i * size..(i + 1) * size];
        match t.storage.dtype {
            DType::F32 => f32::from_le_bytes(b.try_into().expect("4")),
            DType::F64 => f64::from_le_bytes(b.try_into().expect("8")) as f32,
            DType::F16 => f16_to_f32(u16::from_le_bytes([b[0], b[1]])),
            DType::BF16 => f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16),
            _ => unreachable!("float dtypes only"),
        }
    };
    let mut out = Vec::with_capacity(count);
    let mut index = vec![0usize; t.shape.len()];
    for _ in 0..count {
        let at = t.offset
            + index
                .iter()
                .zip(&t.stride)
                .map(|(i, s)| i * s)
                .sum::<usize>();
        out.push(read(at));
        // advance the row-major multi-index
        for d in (0..index.len()).rev() {
            index[d] += 1;
            if index[d] < t.shape[d] {
                break;
            }
            index[d] = 0;
        }
    }
    Ok(out)
}

/// IEEE half to single precision.
pub fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let frac = (h & 0x3ff) as u32;
    let bits = match exp {
        0 if frac == 0 => sign,
        0 => {
            // subnormal: normalise the fraction
            let mut e = 127 - 15 + 1;
            let mut f = frac;
            while f & 0x400 == 0 {
                f <<= 1;
                e -= 1;
            }
            sign | (e << 23) | ((f & 0x3ff) << 13)
        }
        0x1f => sign | 0x7f80_0000 | (frac << 13),
        _ => sign | ((exp + 127 - 15) << 23) | (frac << 13),
    };
    f32::from_bits(bits)
}
