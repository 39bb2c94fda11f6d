//! Shared build script for every crate whose binaries or tests link libtorch: it bakes the
//! libtorch folder into the rpath so `avp` runs without LD_LIBRARY_PATH, and keeps libtorch's
//! CUDA libraries linked when that libtorch has them. (`main` is `pub` so a crate with a build
//! script of its own, models/build.rs, can call it.)
use std::path::Path;

/// libtorch's CUDA half. No code calls into these, so with rustc's default `--as-needed` the
/// linker drops them, yet their initialisers are what register the CUDA backend: without them
/// libtorch reports 0 devices on any machine (tch-rs issues #177, #980).
const CUDA_LIBRARIES: &[&str] = &["torch_cuda", "c10_cuda"];

pub fn main() {
    // torch-sys (links = "tch") exports its lib folder to direct dependents.
    let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        return;
    };
    let lib = std::fs::canonicalize(&lib).unwrap_or_else(|_| lib.into());
    // Rerun when that folder changes (a CUDA libtorch replacing a CPU-only one), not on every
    // edit of the crate.
    println!("cargo:rerun-if-changed={}", lib.display());
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    link_cuda_libraries(&lib);
}

/// Links the CUDA libraries present in `lib` even though nothing uses their symbols; a CPU-only
/// libtorch has none, and then this adds nothing.
fn link_cuda_libraries(lib: &Path) {
    let present: Vec<&str> = CUDA_LIBRARIES
        .iter()
        .copied()
        .filter(|name| lib.join(format!("lib{name}.so")).exists())
        .collect();
    if present.is_empty() {
        return;
    }
    // push/pop-state: the libraries rustc lists after these arguments keep its --as-needed.
    println!("cargo:rustc-link-arg=-Wl,--push-state,--no-as-needed");
    for name in present {
        println!("cargo:rustc-link-arg=-l{name}");
    }
    println!("cargo:rustc-link-arg=-Wl,--pop-state");
}
