//! Which path a tensor takes, decided once for every kernel: the fused autodiff kernel on
//! the CPU training backend, the fused forward on the CPU inference backend, burn's own
//! module on every other backend and dtype.

use super::cpu::downcast;
use crate::{CpuBackend, CpuTrainBackend as Ad};
use burn::tensor::backend::Backend;
use burn::tensor::{DType, Tensor};
use std::cell::Cell;

thread_local! {
    /// Set within [`with_burn_modules`] on this thread only.
    static BURN_MODULES: Cell<bool> = const { Cell::new(false) };
}

/// Run `f` with burn's modules in place of the fused kernels for every layer called on
/// this thread (the step benchmark times both in one process); other threads, and this
/// one afterwards (also when `f` panics), keep the fused kernels.
pub fn with_burn_modules<T>(f: impl FnOnce() -> T) -> T {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            BURN_MODULES.with(|b| b.set(self.0));
        }
    }
    let _restore = Restore(BURN_MODULES.with(|b| b.replace(true)));
    f()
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

/// The path `x` takes (f32 on a CPU backend, outside [`with_burn_modules`]).
pub(crate) fn route<B: Backend, const D: usize>(x: Tensor<B, D>) -> Route<B, D> {
    if x.dtype() != DType::F32 || BURN_MODULES.with(Cell::get) {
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

#[cfg(test)]
mod tests {
    use super::*;

    fn path_of<B: Backend>(x: Tensor<B, 1>) -> &'static str {
        match route(x) {
            Route::Train(_) => "train",
            Route::Infer(_) => "infer",
            Route::Burn(_) => "burn",
        }
    }

    #[test]
    fn burn_modules_hold_within_the_closure_on_its_thread_only() {
        let x = || Tensor::<Ad, 1>::from_floats([1.0, 2.0], &Default::default());
        let y = || Tensor::<CpuBackend, 1>::from_floats([1.0], &Default::default());
        assert_eq!(path_of(x()), "train");
        assert_eq!(path_of(y()), "infer");
        with_burn_modules(|| {
            assert_eq!(path_of(x()), "burn");
            assert_eq!(path_of(y()), "burn");
            // Another thread keeps the fused kernels.
            std::thread::spawn(move || assert_eq!(path_of(x()), "train"))
                .join()
                .unwrap();
        });
        assert_eq!(path_of(x()), "train");
        // A panic inside still restores the kernels.
        let _ = std::panic::catch_unwind(|| with_burn_modules(|| panic!("inside")));
        assert_eq!(path_of(x()), "train");
    }
}
