//! The CUDA check behind `--device cuda[:N]` (the flag itself is `liploc_cli::Device`):
//! the driver is asked first, so a machine without a driver or with fewer GPUs gets an
//! error message rather than a panic deep inside the backend.

/// Is CUDA device `index` usable? Without the `cuda` feature: never.
pub fn check_cuda(index: usize, binary: &str) -> Result<(), String> {
    #[cfg(feature = "cuda")]
    {
        let _ = binary;
        // SAFETY: only probes whether the driver library can be loaded.
        if !unsafe { cudarc::driver::sys::is_culib_present() } {
            return Err(
                "--device cuda: the CUDA driver library (libcuda.so) was not found; is an NVIDIA driver installed?"
                    .into(),
            );
        }
        cudarc::driver::result::init().map_err(|e| format!("--device cuda: driver: {e:?}"))?;
        let count = cudarc::driver::result::device::get_count()
            .map_err(|e| format!("--device cuda: driver: {e:?}"))?;
        if index >= count.max(0) as usize {
            return Err(format!(
                "--device cuda:{index}: this machine has {count} CUDA device(s)"
            ));
        }
        Ok(())
    }
    #[cfg(not(feature = "cuda"))]
    {
        let _ = index;
        Err(format!(
            "this {binary} was built without CUDA; rebuild with `cargo build --release -p {binary} --features cuda` (set CUDARC_CUDA_VERSION=13000)"
        ))
    }
}

/// Work written once for every burn backend: each binary's stage, run by [`on_backend`].
pub trait BackendTask {
    type Output;
    fn run<B: burn::tensor::backend::Backend>(self, device: &B::Device) -> Self::Output;
}

/// Runs `task` on the CPU backend (`cuda: None`) or on CUDA device N (`Some(N)`, after
/// [`check_cuda`] accepted it): the one place where a binary picks its backend.
pub fn on_backend<T: BackendTask>(cuda: Option<usize>, task: T) -> T::Output {
    match cuda {
        None => {
            liploc_kernels::setup();
            task.run::<crate::CpuBackend>(&Default::default())
        }
        #[cfg(feature = "cuda")]
        Some(index) => {
            task.run::<burn::backend::Cuda>(&burn::backend::cuda::CudaDevice::new(index))
        }
        #[cfg(not(feature = "cuda"))]
        Some(_) => unreachable!("check_cuda refuses CUDA in a build without it"),
    }
}

/// Work for one replica on each of several devices of one backend (data-parallel
/// training), run by [`on_devices`].
pub trait DevicesTask {
    type Output;
    fn run<B: burn::tensor::backend::Backend>(self, devices: &[B::Device]) -> Self::Output;
}

/// Runs `task` on `replicas` CPU workers (`cuda: None`) or on the CUDA devices numbered
/// in `cuda` (each accepted by [`check_cuda`]).
pub fn on_devices<T: DevicesTask>(cuda: Option<&[usize]>, replicas: usize, task: T) -> T::Output {
    match cuda {
        None => {
            liploc_kernels::setup();
            task.run::<crate::CpuBackend>(&vec![Default::default(); replicas])
        }
        #[cfg(feature = "cuda")]
        Some(indices) => {
            let devices: Vec<_> = indices
                .iter()
                .map(|&i| burn::backend::cuda::CudaDevice::new(i))
                .collect();
            task.run::<burn::backend::Cuda>(&devices)
        }
        #[cfg(not(feature = "cuda"))]
        Some(_) => unreachable!("check_cuda refuses CUDA in a build without it"),
    }
}
