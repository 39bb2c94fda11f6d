//! Shared build script for every crate whose binaries or tests link libtorch: it bakes the
//! libtorch folder into the rpath so `avp` runs without LD_LIBRARY_PATH. (`pub` so a crate with
//! a build script of its own can call it.)
pub fn main() {
    // torch-sys (links = "tch") exports its lib folder to direct dependents.
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        let lib = std::fs::canonicalize(&lib).unwrap_or_else(|_| lib.into());
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    }
}
