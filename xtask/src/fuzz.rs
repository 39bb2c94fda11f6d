//! The fuzz smoke run of `cargo xtask test`: the protocol's decoders (edge link, NUC datagrams,
//! the point-cloud stream) under libFuzzer for a short while each, on the stable toolchain.
//!
//! cargo-fuzz's default AddressSanitizer needs `-Zsanitizer`, i.e. nightly; `--sanitizer none`
//! keeps only the coverage instrumentation (`-Cpasses=sancov-module`, stable `-C` flags), and
//! libFuzzer still catches every panic, overflow and debug assertion. The protocol crate has no
//! `unsafe`, so ASan would add little. The fuzz crate is its own workspace
//! (`protocol/fuzz/Cargo.toml`), so its flags never touch the main build.

use crate::{run_in, Result};
use std::path::Path;
use std::process::Command;

/// Each target, and whether it has a committed seed corpus (`seeds/TARGET`): the edge-link
/// decoders, the authenticated NUC datagrams (postcard behind a valid MAC), and the
/// point-cloud stream (lengths, then bodies inside valid frames).
const TARGETS: &[(&str, bool)] = &[
    ("decoder", true),
    ("nuc_datagram", false),
    ("cloud_stream", true),
];
/// Long enough to get past the seeds into real mutation, short enough for every test run.
const SECONDS: u32 = 30;

/// Installs cargo-fuzz if needed and fuzzes each target for [`SECONDS`] (plus build time).
pub fn smoke(root: &Path) -> Result {
    install_cargo_fuzz()?;
    let dir = root.join("protocol/fuzz");
    for &(target, has_seeds) in TARGETS {
        // The working corpus is git-ignored, and libFuzzer refuses a corpus path that is missing.
        let corpus = format!("corpus/{target}");
        std::fs::create_dir_all(dir.join(&corpus))
            .map_err(|e| format!("cannot create {}: {e}", dir.join(&corpus).display()))?;
        let seeds = format!("seeds/{target}");
        let time = format!("-max_total_time={SECONDS}");
        // The first corpus directory receives new inputs; the committed seeds are only read.
        let mut args = vec!["fuzz", "run", "--sanitizer", "none", target, &corpus];
        if has_seeds {
            args.push(&seeds);
        }
        args.extend(["--", &time]);
        run_in(&dir, env!("CARGO"), &args)?;
    }
    Ok(())
}

fn install_cargo_fuzz() -> Result {
    let present = Command::new(env!("CARGO"))
        .args(["fuzz", "--version"])
        .output()
        .is_ok_and(|o| o.status.success());
    if present {
        return Ok(());
    }
    run_in(
        Path::new("."),
        env!("CARGO"),
        &["install", "cargo-fuzz", "--locked"],
    )
}
