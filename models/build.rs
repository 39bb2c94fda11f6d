//! The shared libtorch rpath script, plus the C++ shim of `src/multi_tensor.rs`, compiled
//! against the headers of the libtorch that torch-sys links.
use std::path::PathBuf;

#[path = "../build/libtorch_rpath.rs"]
mod libtorch_rpath;

const SHIM: &str = "csrc/multi_tensor.cpp";

fn main() {
    libtorch_rpath::main();
    println!("cargo:rerun-if-changed={SHIM}");
    println!("cargo:rerun-if-env-changed=LIBTORCH_CXX11_ABI");
    // torch-sys (links = "tch") exports its lib folder; the headers sit beside it.
    let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        panic!("torch-sys did not export DEP_TCH_LIBTORCH_LIB (run `cargo xtask setup`)");
    };
    let include = PathBuf::from(lib).join("../include");
    // The same ABI as torch-sys's own C++ (its default is the C++11 ABI).
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".into());
    cc::Build::new()
        .cpp(true)
        .pic(true)
        .std("c++17")
        .include(include)
        .define("_GLIBCXX_USE_CXX11_ABI", abi.as_str())
        .warnings(false)
        .file(SHIM)
        .compile("avp_multi_tensor");
}
