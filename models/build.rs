//! The shared libtorch rpath script, plus the C++ shim of `src/multi_tensor.rs`, compiled
//! against the headers of the libtorch that torch-sys links, found the way torch-sys finds them.
//!
//! Anything missing (no libtorch, no headers, a libtorch without the fused kernels, no C++
//! compiler) stops the build here with a message saying what and where, rather than as
//! undefined symbols at link time.
use std::path::{Path, PathBuf};

#[path = "../build/libtorch_rpath.rs"]
mod libtorch_rpath;

const SHIM: &str = "csrc/multi_tensor.cpp";
/// Headers of the kernels the shim calls (libtorch ≥ 2.0 has both).
const HEADERS: &[&str] = &["ATen/ops/_fused_adamw.h", "ATen/ops/_foreach_lerp.h"];

fn main() {
    libtorch_rpath::main();
    println!("cargo:rerun-if-changed={SHIM}");
    for var in [
        "LIBTORCH_CXX11_ABI",
        "LIBTORCH_INCLUDE",
        "LIBTORCH_USE_PYTORCH",
    ] {
        println!("cargo:rerun-if-env-changed={var}");
    }
    // torch-sys (links = "tch") exports its lib folder; the headers sit beside it, in the
    // libtorch archive (LIBTORCH/lib, LIBTORCH/include) as in the PyTorch wheel (torch/lib,
    // torch/include), unless LIBTORCH_INCLUDE puts them elsewhere as torch-sys allows.
    let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        fail(
            "torch-sys exported no libtorch folder (DEP_TCH_LIBTORCH_LIB); run `cargo xtask setup`",
        )
    };
    let include = match std::env::var_os("LIBTORCH_INCLUDE") {
        Some(dir) if std::env::var_os("LIBTORCH_USE_PYTORCH").is_none() => {
            PathBuf::from(dir).join("include")
        }
        _ => Path::new(&lib).join("../include"),
    };
    for header in HEADERS {
        if !include.join(header).is_file() {
            fail(&format!(
                "{} not found: the libtorch torch-sys links ({lib}) has no C++ headers in {}, \
                 or no fused AdamW/foreach kernels (libtorch 2.0 or later has them); \
                 run `cargo xtask setup` or set LIBTORCH_INCLUDE",
                header,
                include.display()
            ))
        }
    }
    let abi = cxx11_abi();
    let built = cc::Build::new()
        .cpp(true)
        .pic(true)
        .std("c++17")
        .include(&include)
        // As torch-sys compiles its own C++ (libtch).
        .define("_GLIBCXX_USE_CXX11_ABI", abi.as_str())
        .define("GLOG_USE_GLOG_EXPORT", None)
        .warnings(false)
        .file(SHIM)
        .try_compile("avp_multi_tensor");
    if let Err(e) = built {
        fail(&format!(
            "compiling {SHIM} against {}: {e}",
            include.display()
        ))
    }
}

/// The C++ ABI torch-sys compiles with: PyTorch's own with LIBTORCH_USE_PYTORCH, else
/// LIBTORCH_CXX11_ABI (default 1).
fn cxx11_abi() -> String {
    if std::env::var_os("LIBTORCH_USE_PYTORCH").is_none() {
        return std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".into());
    }
    let python = match std::env::var_os("VIRTUAL_ENV") {
        Some(_) => "python",
        None => "python3",
    };
    let out = std::process::Command::new(python)
        .args([
            "-c",
            "import torch; print(int(torch._C._GLIBCXX_USE_CXX11_ABI))",
        ])
        .output();
    match out {
        Ok(o) if o.status.success() => String::from_utf8_lossy(&o.stdout).trim().to_owned(),
        _ => fail(&format!(
            "LIBTORCH_USE_PYTORCH is set but `{python}` could not tell PyTorch's C++ ABI"
        )),
    }
}

fn fail(message: &str) -> ! {
    eprintln!("error: avp-models: {message}");
    std::process::exit(1)
}
