//! `--device cpu|cuda[:N]` as the stages take it. A CUDA device is checked with the
//! driver first, so a machine without a driver or with fewer GPUs gets an error message
//! rather than a panic deep inside the backend.

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceChoice {
    Cpu,
    Cuda(usize),
}

pub fn parse_device(s: &str) -> Result<DeviceChoice, String> {
    match s {
        "cpu" => Ok(DeviceChoice::Cpu),
        "cuda" => Ok(DeviceChoice::Cuda(0)),
        _ => match s.strip_prefix("cuda:").map(str::parse) {
            Some(Ok(n)) => Ok(DeviceChoice::Cuda(n)),
            _ => Err(format!("unknown device '{s}' (cpu, cuda, cuda:N)")),
        },
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_names() {
        assert_eq!(parse_device("cpu"), Ok(DeviceChoice::Cpu));
        assert_eq!(parse_device("cuda"), Ok(DeviceChoice::Cuda(0)));
        assert_eq!(parse_device("cuda:3"), Ok(DeviceChoice::Cuda(3)));
        for bad in ["gpu", "cuda:", "cuda:x", "cuda:-1", "CPU"] {
            assert!(
                parse_device(bad).unwrap_err().contains("unknown device"),
                "{bad}"
            );
        }
    }
}
