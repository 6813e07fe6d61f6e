//! The CPU backend's tensors seen from inside a kernel: backend downcasts, f32 values
//! read in place, buffers to overwrite, and the autodiff record of a fused operation.

use crate::{CpuBackend, CpuTrainBackend as Ad};
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::ops::{Backward, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::tensor::backend::Backend;
use burn::tensor::ops::FloatTensor;
use burn::tensor::{Shape, Tensor, TensorData, TensorPrimitive};
use std::any::Any;

/// `x` as a `U` when it is one (same type), else `x` back (without an allocation).
pub fn downcast<T: 'static, U: 'static>(x: T) -> Result<U, T> {
    let mut slot = Some(x);
    match (&mut slot as &mut dyn Any).downcast_mut::<Option<U>>() {
        Some(u) => Ok(u.take().expect("just filled")),
        None => Err(slot.take().expect("just filled")),
    }
}

/// A reference to `x` as the type it is known to be (a backend checked a moment before).
pub(crate) fn same_ref<T: 'static, U: 'static>(x: &T) -> &U {
    (x as &dyn Any)
        .downcast_ref()
        .unwrap_or_else(|| unreachable!("the backend was matched before"))
}

/// `x` as the type it is known to be (a backend checked a moment before).
pub fn same<T: 'static, U: 'static>(x: T) -> U {
    downcast(x).unwrap_or_else(|_| unreachable!("the backend was matched before"))
}

pub(crate) fn primitive<const D: usize>(t: Tensor<Ad, D>) -> FloatTensor<Ad> {
    t.into_primitive().tensor()
}

/// The output `out` of operation `op` on `parents`, recorded in the autodiff graph with
/// the state its backward needs (built only when a parent wants a gradient).
pub(crate) fn record<BO, const N: usize, const D: usize>(
    op: BO,
    parents: [&FloatTensor<Ad>; N],
    out: FlexTensor,
    state: impl FnOnce() -> BO::State,
) -> Tensor<Ad, D>
where
    BO: Backward<CpuBackend, N>,
{
    let nodes = parents.map(|p| p.node.clone());
    let t = match op
        .prepare::<NoCheckpointing>(nodes)
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(state(), out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Tensor::from_primitive(TensorPrimitive::Float(t))
}

/// A CPU tensor of `data` in `shape`, as backend `B` (which is the CPU backend).
pub(crate) fn cpu_tensor<B: Backend, const D: usize>(data: Vec<f32>, shape: Shape) -> Tensor<B, D> {
    same(Tensor::<CpuBackend, D>::from_primitive(
        TensorPrimitive::Float(flex(data, shape)),
    ))
}

/// A CPU tensor's f32 values in row-major order, read in place when the tensor is
/// contiguous (copied only from a strided view); cloning shares them.
#[derive(Debug, Clone)]
pub(crate) struct Values(FlexTensor);

impl std::ops::Deref for Values {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        self.0.as_slice().expect("contiguous f32")
    }
}

pub(crate) fn contiguous_f32(t: &FlexTensor) -> Values {
    Values(t.to_contiguous())
}

/// An inference-backend tensor's f32 values, as [`contiguous_f32`] reads them.
pub(crate) fn cpu_values<const D: usize>(t: Tensor<CpuBackend, D>) -> Values {
    contiguous_f32(&t.into_primitive().tensor())
}

/// A CPU tensor as a contiguous buffer to overwrite in place (a backward's incoming
/// gradient, an optimiser's parameter): burn's own buffer when nothing else holds it (no
/// new one to allocate and zero), else a copy (`storage_mut` copies a shared buffer).
pub fn overwritable(t: FlexTensor) -> FlexTensor {
    match t.layout().contiguous_offsets() {
        Some(_) => t,
        None => t.to_contiguous(),
    }
}

/// The f32 values of a tensor made by [`overwritable`], to write.
pub fn values_mut(t: &mut FlexTensor) -> &mut [f32] {
    let (start, end) = t.layout().contiguous_offsets().expect("contiguous");
    &mut t.storage_mut::<f32>()[start..end]
}

pub(crate) fn flex(data: Vec<f32>, shape: Shape) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(data, shape))
}

/// Buffers of `lens` values that `fill` writes whole, without zeroing them first: the
/// kernels overwrite their outputs, and a zeroing pass over memory as large as a
/// product's output costs as much as a small model's element-wise work.
///
/// # Safety
/// `fill` writes every value of every buffer and reads none before writing it.
pub(crate) unsafe fn written_whole<const N: usize>(
    lens: [usize; N],
    fill: impl FnOnce([&mut [f32]; N]),
) -> [Vec<f32>; N] {
    let mut bufs = lens.map(Vec::<f32>::with_capacity);
    // SAFETY: each allocation holds its `len` aligned f32 slots, and the caller's `fill`
    // writes each before it is read.
    let starts = bufs.each_mut().map(|v| v.as_mut_ptr());
    fill(std::array::from_fn(|i| unsafe {
        std::slice::from_raw_parts_mut(starts[i], lens[i])
    }));
    for (v, len) in bufs.iter_mut().zip(lens) {
        // SAFETY: `fill` has written all `len` values (the caller's promise).
        unsafe { v.set_len(len) };
    }
    bufs
}
