//! Which path a tensor takes, decided once for every kernel: the fused autodiff kernel on
//! the CPU training backend, the fused forward on the CPU inference backend, burn's own
//! module on every other backend and dtype.

use super::cpu::downcast;
use crate::{CpuBackend, CpuTrainBackend as Ad};
use burn::tensor::backend::Backend;
use burn::tensor::{DType, Tensor};
use std::sync::atomic::{AtomicBool, Ordering};

static ENABLED: AtomicBool = AtomicBool::new(true);

/// Turn the fused kernels off (burn's modules everywhere) or on again: only for the step
/// benchmark, which times both in one process.
pub fn set_enabled(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

/// A tensor of backend `B`, as the backend it is.
pub(crate) enum Route<B: Backend, const D: usize> {
    /// The CPU training backend (autodiff): a fused operation with its own backward.
    Train(Tensor<Ad, D>),
    /// The CPU inference backend: the fused forward alone.
    Infer(Tensor<CpuBackend, D>),
    /// Any other backend or dtype: burn's module.
    Burn(Tensor<B, D>),
}

/// The path `x` takes (f32 on a CPU backend, unless the kernels are turned off).
pub(crate) fn route<B: Backend, const D: usize>(x: Tensor<B, D>) -> Route<B, D> {
    if x.dtype() != DType::F32 || !ENABLED.load(Ordering::Relaxed) {
        return Route::Burn(x);
    }
    match downcast::<_, Tensor<Ad, D>>(x) {
        Ok(t) => Route::Train(t),
        Err(x) => match downcast::<_, Tensor<CpuBackend, D>>(x) {
            Ok(t) => Route::Infer(t),
            Err(x) => Route::Burn(x),
        },
    }
}
