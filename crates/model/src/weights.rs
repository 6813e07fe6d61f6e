//! Weights in and out under the release's PyTorch `state_dict` key names, as
//! safetensors: `encoder_camera.model.blocks.0.attn.qkv.weight`, ... Burn stores Linear
//! weights as [in, out] and names LayerNorm/BatchNorm parameters gamma/beta; PyTorch uses
//! [out, in] and weight/bias. The mapping is applied here and nowhere else.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::{BTreeMap, BTreeSet, HashMap};

/// Key of the parameter at `path` (burn field names), whose parent is `parent` ("Struct:Linear").
fn torch_key(path: &[String], parent: &str) -> (String, bool) {
    let mut parts: Vec<String> = Vec::with_capacity(path.len());
    for (i, seg) in path.iter().enumerate() {
        let last = i + 1 == path.len();
        let s = match seg.as_str() {
            "model_vit" | "model_resnet" => "model".to_string(),
            "downsample_conv" => "downsample.0".to_string(),
            "downsample_bn" => "downsample.1".to_string(),
            "gamma" if last => "weight".to_string(),
            "beta" if last => "bias".to_string(),
            other => other.to_string(),
        };
        parts.push(s);
    }
    let transpose = parent == "Struct:Linear" && path.last().map(String::as_str) == Some("weight");
    (parts.join("."), transpose)
}

#[derive(Default)]
struct PathStack {
    names: Vec<String>,
    parents: Vec<String>,
}

impl PathStack {
    fn enter(&mut self, name: &str, container: &str) {
        self.names.push(name.to_string());
        self.parents.push(container.to_string());
    }
    fn exit(&mut self) {
        self.names.pop();
        self.parents.pop();
    }
    fn key(&self) -> (String, bool) {
        torch_key(
            &self.names,
            self.parents.last().map(String::as_str).unwrap_or(""),
        )
    }
}

/// One exported tensor.
pub struct NamedTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

struct Collector {
    stack: PathStack,
    out: BTreeMap<String, NamedTensor>,
    batch_norms: BTreeSet<String>,
}

impl<B: Backend> ModuleVisitor<B> for Collector {
    fn enter_module(&mut self, name: &str, container_type: &str) {
        self.stack.enter(name, container_type);
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.stack.exit();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let (key, transpose) = self.stack.key();
        if self.stack.parents.last().map(String::as_str) == Some("Struct:BatchNorm") {
            if let Some((prefix, _)) = key.rsplit_once('.') {
                self.batch_norms.insert(prefix.to_string());
            }
        }
        let t = if transpose {
            param.val().transpose()
        } else {
            param.val()
        };
        let (shape, data) = (t.dims().to_vec(), t.into_data());
        let data = data.convert::<f32>().to_vec::<f32>().expect("float tensor");
        self.out.insert(key, NamedTensor { shape, data });
    }
}

/// All parameters (and BatchNorm running statistics) under their PyTorch names.
pub fn named_tensors<B: Backend, M: Module<B>>(
    module: &M,
) -> (BTreeMap<String, NamedTensor>, BTreeSet<String>) {
    let mut c = Collector {
        stack: PathStack::default(),
        out: BTreeMap::new(),
        batch_norms: BTreeSet::new(),
    };
    module.visit(&mut c);
    (c.out, c.batch_norms)
}

/// The tensors an export writes: parameters and running statistics under PyTorch names
/// (less `skip`), and the BatchNorm layers that need a `num_batches_tracked` buffer.
fn export_set<B: Backend, M: Module<B>>(
    module: &M,
    skip: &[&str],
) -> (Vec<(String, NamedTensor)>, Vec<String>) {
    let (tensors, batch_norms) = named_tensors(module);
    let tensors = tensors
        .into_iter()
        .filter(|(k, _)| !skip.contains(&k.as_str()))
        .collect();
    let counters = batch_norms
        .into_iter()
        .map(|bn| format!("{bn}.num_batches_tracked"))
        .collect();
    (tensors, counters)
}

/// Serialise a module as safetensors with PyTorch names. `skip` drops keys that the
/// release's model does not have (e.g. `logit_scale`); BatchNorm layers get the
/// `num_batches_tracked` buffer PyTorch expects.
pub fn to_safetensors<B: Backend, M: Module<B>>(
    module: &M,
    skip: &[&str],
    metadata: HashMap<String, String>,
) -> Vec<u8> {
    let (tensors, counters) = export_set(module, skip);
    let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = tensors
        .into_iter()
        .map(|(k, t)| {
            (
                k,
                Dtype::F32,
                t.shape,
                t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            )
        })
        .collect();
    for key in counters {
        owned.push((key, Dtype::I64, vec![], 0i64.to_le_bytes().to_vec()));
    }
    let views: Vec<(String, TensorView<'_>)> = owned
        .iter()
        .map(|(k, d, s, b)| {
            (
                k.clone(),
                TensorView::new(*d, s.clone(), b).expect("consistent"),
            )
        })
        .collect();
    // Sorted header keys: the same weights give the same bytes.
    liploc_core::tensorfile::canonical_header(
        safetensors::serialize(views, Some(metadata)).expect("serialise to memory"),
    )
}

/// The same export as a `torch.save` archive, for `torch.load` + `load_state_dict`.
/// `provenance` goes into the archive as `<archive_name>/liploc.json`.
pub fn to_pth<B: Backend, M: Module<B>>(
    module: &M,
    skip: &[&str],
    archive_name: &str,
    provenance: &str,
) -> Vec<u8> {
    let (tensors, counters) = export_set(module, skip);
    let mut entries: Vec<liploc_pth::Entry<'_>> = tensors
        .iter()
        .map(|(k, t)| liploc_pth::Entry {
            name: k,
            shape: &t.shape,
            values: liploc_pth::Values::F32(&t.data),
        })
        .collect();
    for key in &counters {
        entries.push(liploc_pth::Entry {
            name: key,
            shape: &[],
            values: liploc_pth::Values::I64(&[0]),
        });
    }
    liploc_pth::write_state_dict(
        &entries,
        archive_name,
        &[("liploc.json", provenance.as_bytes())],
    )
    .expect("shapes match their data")
}

/// What an import found.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct ImportReport {
    pub loaded: usize,
    /// Keys the module has but the file does not.
    pub missing: Vec<String>,
    /// Keys present in both with different shapes: (key, file shape, module shape).
    pub mismatched: Vec<(String, Vec<usize>, Vec<usize>)>,
    /// Keys of the file no parameter asked for.
    pub unused: Vec<String>,
}

/// Keys of ours that the release's model does not have: left out of a release export,
/// and allowed to be missing from a release checkpoint (they keep their initial value).
pub const NOT_IN_RELEASE: [&str; 3] = [
    "logit_scale",
    "range_head_camera.weight",
    "range_head_camera.bias",
];

impl ImportReport {
    pub fn is_complete(&self) -> bool {
        self.missing.is_empty() && self.mismatched.is_empty()
    }

    /// Complete but for keys the release's model lacks.
    pub fn fits_release(&self) -> bool {
        self.mismatched.is_empty()
            && self
                .missing
                .iter()
                .all(|k| NOT_IN_RELEASE.contains(&k.as_str()))
    }

    /// A short description of what went wrong (first few of each).
    pub fn problems(&self) -> String {
        let few = |v: &[String]| v.iter().take(5).cloned().collect::<Vec<_>>().join(", ");
        let mut out = Vec::new();
        if !self.missing.is_empty() {
            out.push(format!(
                "{} missing (e.g. {})",
                self.missing.len(),
                few(&self.missing)
            ));
        }
        if !self.mismatched.is_empty() {
            let m: Vec<String> = self
                .mismatched
                .iter()
                .take(5)
                .map(|(k, a, b)| format!("{k}: file {a:?} vs model {b:?}"))
                .collect();
            out.push(format!(
                "{} with other shapes ({})",
                self.mismatched.len(),
                m.join("; ")
            ));
        }
        out.join("; ")
    }
}

/// Source tensors by name (f32), from a safetensors file.
pub struct TensorSource {
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
}

impl TensorSource {
    pub fn from_safetensors(bytes: &[u8]) -> Result<Self, String> {
        let st =
            SafeTensors::deserialize(bytes).map_err(|e| format!("not a safetensors file: {e}"))?;
        let mut tensors = HashMap::new();
        for name in st.names() {
            let t = st.tensor(name).expect("listed");
            let data: Vec<f32> = match t.dtype() {
                Dtype::F32 => t
                    .data()
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes(c.try_into().expect("4")))
                    .collect(),
                Dtype::F16 => t
                    .data()
                    .chunks_exact(2)
                    .map(|c| liploc_pth::f16_to_f32(u16::from_le_bytes([c[0], c[1]])))
                    .collect(),
                Dtype::BF16 => t
                    .data()
                    .chunks_exact(2)
                    .map(|c| f32::from_bits((u16::from_le_bytes([c[0], c[1]]) as u32) << 16))
                    .collect(),
                Dtype::F64 => t
                    .data()
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().expect("8")) as f32)
                    .collect(),
                _ => continue, // integer buffers (num_batches_tracked) carry no weights
            };
            // DataParallel checkpoints prefix every key with `module.`.
            let key = name.strip_prefix("module.").unwrap_or(name).to_string();
            tensors.insert(key, (t.shape().to_vec(), data));
        }
        Ok(Self { tensors })
    }

    /// Tensors under PyTorch names, as [`named_tensors`] gives them.
    pub fn from_named(tensors: &BTreeMap<String, NamedTensor>) -> Self {
        let tensors = tensors
            .iter()
            .map(|(k, t)| (k.clone(), (t.shape.clone(), t.data.clone())))
            .collect();
        Self { tensors }
    }

    /// The tensors by name, the form [`named_tensors`] gives.
    pub fn into_named(self) -> BTreeMap<String, NamedTensor> {
        self.tensors
            .into_iter()
            .map(|(k, (shape, data))| (k, NamedTensor { shape, data }))
            .collect()
    }

    /// A PyTorch checkpoint (`torch.save` zip: a timm `.pth`, the release's `best.pth`).
    pub fn from_pth(bytes: &[u8]) -> Result<Self, String> {
        let dict = liploc_pth::read_state_dict(bytes).map_err(|e| e.to_string())?;
        let tensors = dict
            .tensors
            .into_iter()
            .map(|(name, t)| {
                let key = name.strip_prefix("module.").unwrap_or(&name).to_string();
                (key, (t.shape, t.data))
            })
            .collect();
        Ok(Self { tensors })
    }

    /// safetensors or `.pth`, told apart by content, not by the file name.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, String> {
        if liploc_pth::is_pth(bytes) {
            Self::from_pth(bytes)
        } else {
            Self::from_safetensors(bytes)
        }
    }

    pub fn keys(&self) -> impl Iterator<Item = &String> {
        self.tensors.keys()
    }
}

struct Loader<'a> {
    stack: PathStack,
    source: &'a TensorSource,
    /// Module key prefix to load (e.g. `encoder_camera.model.`), and the prefix the file's
    /// keys have instead (e.g. `` for a timm checkpoint).
    module_prefix: String,
    file_prefix: String,
    report: ImportReport,
    used: BTreeSet<String>,
}

impl<B: Backend> ModuleMapper<B> for Loader<'_> {
    fn enter_module(&mut self, name: &str, container_type: &str) {
        self.stack.enter(name, container_type);
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.stack.exit();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let (key, transpose) = self.stack.key();
        let Some(rest) = key.strip_prefix(&self.module_prefix) else {
            return param;
        };
        let file_key = format!("{}{rest}", self.file_prefix);
        let (id, tensor, mapper): (ParamId, Tensor<B, D>, _) = param.consume();
        let module_shape = tensor.dims().to_vec();
        let expected: Vec<usize> = if transpose {
            module_shape.iter().rev().copied().collect()
        } else {
            module_shape.clone()
        };
        match self.source.tensors.get(&file_key) {
            None => {
                self.report.missing.push(file_key);
                Param::from_mapped_value(id, tensor, mapper)
            }
            Some((shape, _)) if *shape != expected => {
                self.report
                    .mismatched
                    .push((file_key, shape.clone(), expected));
                Param::from_mapped_value(id, tensor, mapper)
            }
            Some((shape, data)) => {
                self.used.insert(file_key);
                self.report.loaded += 1;
                let device = tensor.device();
                let require_grad = tensor.is_require_grad();
                let loaded: Tensor<B, D> = if transpose {
                    Tensor::<B, 2>::from_data(TensorData::new(data.clone(), shape.clone()), &device)
                        .transpose()
                        .reshape(tensor.shape())
                } else {
                    Tensor::from_data(TensorData::new(data.clone(), shape.clone()), &device)
                };
                Param::from_mapped_value(id, loaded.set_require_grad(require_grad), mapper)
            }
        }
    }
}

/// Load the parameters whose key starts with `module_prefix` from `source`, where the
/// file names them with `file_prefix` instead. Nothing is changed when the report is
/// not complete is the caller's decision: the module returned has what matched.
pub fn load_from<B: Backend, M: Module<B>>(
    module: M,
    source: &TensorSource,
    module_prefix: &str,
    file_prefix: &str,
) -> (M, ImportReport) {
    let mut loader = Loader {
        stack: PathStack::default(),
        source,
        module_prefix: module_prefix.to_string(),
        file_prefix: file_prefix.to_string(),
        report: ImportReport::default(),
        used: BTreeSet::new(),
    };
    let module = module.map(&mut loader);
    let mut report = loader.report;
    let used = loader.used;
    report.unused = source
        .tensors
        .keys()
        .filter(|k| k.starts_with(file_prefix) && !used.contains(*k))
        .cloned()
        .collect();
    report.unused.sort();
    (module, report)
}
