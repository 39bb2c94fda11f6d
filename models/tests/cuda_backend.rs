//! Issue 15: with a CUDA-enabled libtorch, its CUDA backend must be registered in our processes,
//! GPU or not. The linker drops `libtorch_cuda.so` (nothing calls it directly) unless
//! `build/libtorch_rpath.rs` keeps it, and then libtorch reports 0 devices on any machine.
//!
//! The check needs no GPU: the backend's kernels and hooks are registered by the initialisers of
//! `libtorch_cuda.so`, so it suffices that the library is loaded and that a CUDA tensor then gets
//! as far as CUDA itself (success on a GPU, a driver or device error without one) instead of
//! finding no CUDA kernel at all.
use avp_models::cuda::{self, CudaUnavailable, CUDA_LIBRARY};
use tch::{Device, Kind, Tensor};

/// `cargo xtask test` (CI) sets this: its set-up installs the CUDA wheel, so a CPU-only
/// libtorch there is a broken set-up, not a reason to check less.
const REQUIRE: &str = "AVP_REQUIRE_CUDA_LIBTORCH";

#[test]
fn cuda_backend_is_registered_when_libtorch_has_it() {
    let libtorch = cuda::libtorch_dir().expect("libtorch_cpu.so is loaded");
    if !libtorch.join(CUDA_LIBRARY).exists() {
        cpu_only_libtorch_is_reported(&libtorch);
        return;
    }
    assert!(
        cuda::backend_loaded(),
        "{CUDA_LIBRARY} is in {} but not loaded in this test: the linker dropped it",
        libtorch.display()
    );
    if let Err(e) = Tensor::f_zeros([1], (Kind::Float, Device::Cuda(0))) {
        let message = e.to_string();
        // What libtorch says when no CUDA kernel is registered ("Could not run
        // 'aten::empty.memory_format' with arguments from the 'CUDA' backend").
        assert!(
            !message.contains("'CUDA' backend"),
            "libtorch_cuda.so is loaded but no CUDA kernel is registered: {message}"
        );
    }
    match cuda::device(0) {
        Ok(_) | Err(CudaUnavailable::NoDevice { .. }) => {}
        Err(e) => panic!("with the backend loaded, only a missing GPU may stop cuda:0: {e}"),
    }
}

/// The case the check cannot cover (no CUDA libraries to load): allowed only where asked for,
/// and then `avp` must say it is the libtorch, not the GPU.
fn cpu_only_libtorch_is_reported(libtorch: &std::path::Path) {
    eprintln!(
        "libtorch in {} has no {CUDA_LIBRARY}: checking the CPU-only report instead",
        libtorch.display()
    );
    assert!(
        std::env::var_os(REQUIRE).is_none(),
        "{REQUIRE} is set but the libtorch in {} is CPU-only (no {CUDA_LIBRARY})",
        libtorch.display()
    );
    assert!(matches!(
        cuda::device(0),
        Err(CudaUnavailable::CpuOnlyLibtorch { .. })
    ));
}
