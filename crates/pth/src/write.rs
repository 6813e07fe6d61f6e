//! Writing a state dict in `torch.save`'s zip format, so that `torch.load` in the
//! release's own scripts reads our weights with no conversion step.

use std::io::Write;

use zip::write::SimpleFileOptions;

/// What a tensor holds: f32 weights, or an i64 buffer (`num_batches_tracked`).
pub enum Values<'a> {
    F32(&'a [f32]),
    I64(&'a [i64]),
}

pub struct Entry<'a> {
    pub name: &'a str,
    pub shape: &'a [usize],
    pub values: Values<'a>,
}

/// Protocol-2 pickle opcodes, as CPython's pickler emits them for a state dict.
#[derive(Default)]
struct Pickler {
    out: Vec<u8>,
    memo: u32,
}

impl Pickler {
    fn memoize(&mut self) {
        if self.memo < 256 {
            self.out.extend([b'q', self.memo as u8]);
        } else {
            self.out.push(b'r');
            self.out.extend(self.memo.to_le_bytes());
        }
        self.memo += 1;
    }
    fn global(&mut self, module: &str, name: &str) {
        self.out.push(b'c');
        self.out.extend(format!("{module}\n{name}\n").bytes());
        self.memoize();
    }
    fn string(&mut self, s: &str) {
        self.out.push(b'X');
        self.out.extend((s.len() as u32).to_le_bytes());
        self.out.extend(s.bytes());
        self.memoize();
    }
    fn int(&mut self, v: usize) {
        match u32::try_from(v) {
            Ok(v) if v < 256 => self.out.extend([b'K', v as u8]),
            Ok(v) if v < 65536 => {
                self.out.push(b'M');
                self.out.extend((v as u16).to_le_bytes());
            }
            Ok(v) if v < (1 << 31) => {
                self.out.push(b'J');
                self.out.extend(v.to_le_bytes());
            }
            _ => {
                self.out.extend([0x8a, 8]);
                self.out.extend((v as u64).to_le_bytes());
            }
        }
    }
    fn int_tuple(&mut self, items: &[usize]) {
        self.out.push(b'(');
        for &v in items {
            self.int(v);
        }
        self.out.push(b't');
        self.memoize();
    }
    fn empty_ordered_dict(&mut self) {
        self.global("collections", "OrderedDict");
        self.out.extend([b')', b'R']);
        self.memoize();
    }
}

fn row_major_strides(shape: &[usize]) -> Vec<usize> {
    let mut strides = vec![1; shape.len()];
    for d in (0..shape.len().saturating_sub(1)).rev() {
        strides[d] = strides[d + 1] * shape[d + 1];
    }
    strides
}

/// A `torch.save(state_dict)` archive of `entries`, each in its own contiguous storage.
/// `archive_name` is the folder inside the zip (torch uses the file's stem); `extra` are
/// further records in that folder (provenance), which `torch.load` does not read.
pub fn write_state_dict(
    entries: &[Entry<'_>],
    archive_name: &str,
    extra: &[(&str, &[u8])],
) -> Result<Vec<u8>, String> {
    let mut p = Pickler::default();
    p.out.extend([0x80, 2]);
    p.empty_ordered_dict();
    let mut storages: Vec<Vec<u8>> = Vec::with_capacity(entries.len());
    p.out.push(b'(');
    for e in entries {
        let (class, bytes, numel) = match e.values {
            Values::F32(v) => (
                "FloatStorage",
                v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>(),
                v.len(),
            ),
            Values::I64(v) => (
                "LongStorage",
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                v.len(),
            ),
        };
        if numel != e.shape.iter().product::<usize>() {
            return Err(format!(
                "tensor {}: {numel} values for shape {:?}",
                e.name, e.shape
            ));
        }
        p.string(e.name);
        p.global("torch._utils", "_rebuild_tensor_v2");
        p.out.extend([b'(', b'(']);
        p.string("storage");
        p.global("torch", class);
        p.string(&storages.len().to_string());
        p.string("cpu");
        p.int(numel);
        p.out.extend([b't', b'Q']);
        p.memoize();
        p.int(0);
        p.int_tuple(e.shape);
        p.int_tuple(&row_major_strides(e.shape));
        p.out.push(0x89); // requires_grad = False
        p.empty_ordered_dict(); // backward hooks
        p.out.extend([b't', b'R']);
        p.memoize();
        storages.push(bytes);
        // CPython batches SETITEMS by 1000; torch.load accepts any batch size, but
        // matching keeps the stream ordinary.
        if storages.len().is_multiple_of(1000) {
            p.out.extend([b'u', b'(']);
        }
    }
    p.out.extend([b'u', b'.']);

    let stored = SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let mut put = |name: String, bytes: &[u8]| -> Result<(), String> {
        let opts = stored.large_file(bytes.len() as u64 >= u32::MAX as u64);
        zip.start_file(name.as_str(), opts)
            .map_err(|e| format!("{name}: {e}"))?;
        zip.write_all(bytes).map_err(|e| format!("{name}: {e}"))
    };
    put(format!("{archive_name}/data.pkl"), &p.out)?;
    put(format!("{archive_name}/byteorder"), b"little")?;
    for (i, s) in storages.iter().enumerate() {
        put(format!("{archive_name}/data/{i}"), s)?;
    }
    for (name, bytes) in extra {
        put(format!("{archive_name}/{name}"), bytes)?;
    }
    put(format!("{archive_name}/version"), b"3\n")?;
    Ok(zip.finish().map_err(|e| e.to_string())?.into_inner())
}
