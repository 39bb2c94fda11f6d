//! Whether `--device cuda` can run here, and if not, why.
//!
//! PyTorch registers its CUDA backend from the static initialisers of `libtorch_cuda.so`, so the
//! backend is in the process exactly when that library is loaded. Nothing calls into it directly,
//! so a linker with `--as-needed` drops it and libtorch then reports 0 devices on any machine;
//! `build/libtorch_rpath.rs` keeps it. That is why a missing backend and a missing GPU are told
//! apart here by the loaded objects, not by libtorch's device count (0 in both cases).
use std::path::{Path, PathBuf};

use tch::{Device, Kind, TchError, Tensor};

/// The library whose initialisers register libtorch's CUDA backend.
pub const CUDA_LIBRARY: &str = "libtorch_cuda.so";
const CPU_LIBRARY: &str = "libtorch_cpu.so";

/// Why a CUDA device cannot be used, with what to do.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CudaUnavailable {
    #[error(
        "libtorch's CUDA backend is loaded but no GPU is usable: {reason} (check the NVIDIA \
         driver and GPU with `nvidia-smi`, and CUDA_VISIBLE_DEVICES; or use --device cpu)"
    )]
    NoDevice { reason: String },
    #[error("libtorch sees {devices} CUDA device(s), so there is no cuda:{index}")]
    NoSuchDevice { index: usize, devices: usize },
    #[error(
        "the libtorch in {} is built without CUDA (no {CUDA_LIBRARY}): install PyPI \
         torch==2.11.0 with CUDA (`cargo xtask setup`) and rebuild, or use --device cpu",
        libtorch.display()
    )]
    CpuOnlyLibtorch { libtorch: PathBuf },
    #[error(
        "this binary did not load libtorch's CUDA backend ({CUDA_LIBRARY} in {}): it was \
         linked without it; rebuild it with build/libtorch_rpath.rs, or use --device cpu",
        libtorch.display()
    )]
    BackendNotLoaded { libtorch: PathBuf },
}

/// CUDA device `index`, if libtorch's CUDA backend is loaded and sees it.
pub fn device(index: usize) -> Result<Device, CudaUnavailable> {
    if !backend_loaded() {
        let libtorch = libtorch_dir().unwrap_or_else(|| PathBuf::from("an unknown folder"));
        return Err(if libtorch.join(CUDA_LIBRARY).exists() {
            CudaUnavailable::BackendNotLoaded { libtorch }
        } else {
            CudaUnavailable::CpuOnlyLibtorch { libtorch }
        });
    }
    match usize::try_from(tch::Cuda::device_count()).unwrap_or(0) {
        0 => Err(CudaUnavailable::NoDevice {
            reason: no_device_reason(),
        }),
        devices if index >= devices => Err(CudaUnavailable::NoSuchDevice { index, devices }),
        _ => Ok(Device::Cuda(index)),
    }
}

/// Whether libtorch's CUDA backend is registered in this process.
pub fn backend_loaded() -> bool {
    loaded_library(CUDA_LIBRARY).is_some()
}

/// The folder of the libtorch this process runs (where `libtorch_cpu.so` was loaded from).
pub fn libtorch_dir() -> Option<PathBuf> {
    loaded_library(CPU_LIBRARY).and_then(|p| p.parent().map(Path::to_path_buf))
}

/// The path a shared library named `file_name` was loaded from (Linux: `/proc/self/maps`).
fn loaded_library(file_name: &str) -> Option<PathBuf> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    maps.lines()
        .filter_map(|line| line.split_whitespace().nth(5))
        .map(Path::new)
        .find(|path| path.file_name().is_some_and(|n| n == file_name))
        .map(Path::to_path_buf)
}

/// libtorch's own account of why there is no device (say "Found no NVIDIA driver on your
/// system"): the first line of the error a CUDA tensor raises, without the C++ backtrace.
fn no_device_reason() -> String {
    match Tensor::f_zeros([1], (Kind::Float, Device::Cuda(0))) {
        Ok(_) => "it reports 0 devices".into(),
        Err(TchError::Torch(message)) => first_line(&message),
        Err(e) => first_line(&e.to_string()),
    }
}

fn first_line(text: &str) -> String {
    text.lines().next().unwrap_or_default().trim().into()
}
