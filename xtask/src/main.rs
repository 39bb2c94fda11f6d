//! `cargo xtask <command>`: set-up and orchestration for avp.
//!
//! Deliberately light: it must build on a fresh machine before libtorch, QEMU or the
//! embedded target exist, because installing them is its first job. Its one dependency is
//! `object` (pure Rust, reading ELF files).

mod bench_mcu;
mod demo;
mod flash;
mod fuzz;
mod image;
mod setup;
mod uf2;

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};

const USAGE: &str = "usage: cargo xtask <command>

commands:
  setup    install what is missing (embedded target, Debian packages, libtorch cache); fast when nothing is
  demo     set up, build, and run the main job on the emulated robot: one realtime pouring
           episode through `avp run`, drawn as target/demo/pour_small-i-0.svg
  demo --task pour|cabinet   the same task by task (pour by default; cabinet: assets/policy/cabinet_small)
  demo --episodes N          N held-out episodes (seeds from 100): how many succeed, and the table
  test     set up, then run every test (workspace tests, embedded build, fuzz smoke run, lints)
  firmware build the edge firmware for both boards (QEMU mps2-an386, XIAO nRF52840 Sense)
  bench-mcu  instructions per hop by stage, flash/RAM and wire rate of the firmware under QEMU
  flash    build the XIAO firmware as UF2, check it against the board's bootloader, and copy it
           to the bootloader drive (kept as target/avp-xiao-nrf52840.uf2)
  flash --out FILE   the same, written to FILE only: no board needed
  flash --probe      flash and stream defmt logs with probe-rs through a debug probe instead
";

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (command, rest) = match args.split_first() {
        Some((c, rest)) => (c.as_str(), rest),
        None => ("", &[][..]),
    };
    let result = match (command, rest) {
        ("setup", []) => setup::run(&root()),
        ("demo", flags) => match demo::parse(flags) {
            Some(d) => setup::run(&root()).and_then(|()| demo::run(&root(), d)),
            None => return usage_error(),
        },
        ("test", []) => setup::run(&root()).and_then(|()| test(&root())),
        ("firmware", []) => firmware(&root()),
        ("bench-mcu", []) => bench_mcu::run(&root()),
        ("flash", flags) => match flash::parse(flags) {
            Some(to) => flash::run(&root(), to),
            None => return usage_error(),
        },
        ("-h" | "--help", []) => {
            print!("{USAGE}");
            return ExitCode::SUCCESS;
        }
        _ => return usage_error(),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("xtask: {e}");
            ExitCode::FAILURE
        }
    }
}

/// An unknown command or flag: the usage on stderr, exit code 2.
fn usage_error() -> ExitCode {
    eprint!("{USAGE}");
    ExitCode::from(2)
}

/// The workspace root (xtask lives one level below it).
fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("xtask sits inside the workspace")
        .to_path_buf()
}

pub type Result<T = ()> = std::result::Result<T, String>;

/// Runs a command in `dir`, echoing it, and fails with its exit status.
pub fn run_in(dir: &Path, program: &str, args: &[&str]) -> Result {
    eprintln!("+ {program} {}", args.join(" "));
    let status = Command::new(program)
        .args(args)
        .current_dir(dir)
        .status()
        .map_err(|e| format!("cannot start {program}: {e}"))?;
    if status.success() {
        Ok(())
    } else {
        Err(format!("`{program} {}` failed ({status})", args.join(" ")))
    }
}

fn cargo(dir: &Path, args: &[&str]) -> Result {
    run_in(dir, env!("CARGO"), args)
}

/// Board crates are their own workspaces with their own `.cargo/config.toml` (target,
/// linker scripts), so cargo runs inside their folders.
pub const BOARDS: &[&str] = &["edge/boards/qemu-mps2", "edge/boards/xiao-nrf52840"];

fn board_elf(root: &Path, board: &str, bin: &str) -> PathBuf {
    root.join(board)
        .join("target")
        .join(setup::MCU_TARGET)
        .join("release")
        .join(bin)
}

fn firmware(root: &Path) -> Result {
    for board in BOARDS {
        cargo(&root.join(board), &["build", "--release", "--locked"])?;
    }
    Ok(())
}

fn test(root: &Path) -> Result {
    cargo(root, &["fmt", "--all", "--", "--check"])?;
    // The edge crate must stay no_std: prove it builds for the MCU, then build both boards
    // (the QEMU one is what the HIL tests run).
    cargo(
        root,
        &[
            "build",
            "--package",
            "avp-edge",
            "--target",
            setup::MCU_TARGET,
        ],
    )?;
    firmware(root)?;
    cargo(
        root,
        &[
            "clippy",
            "--workspace",
            "--all-targets",
            "--",
            "-D",
            "warnings",
        ],
    )?;
    // librealsense2 is not packaged here: the live-camera source must still compile, against
    // the bindings' docs-only mode (which links nothing, hence check, not build).
    cargo(
        root,
        &[
            "check",
            "--package",
            "avp-host",
            "--features",
            "realsense-docs-only",
        ],
    )?;
    // Set-up installed the CUDA wheel, so models/tests/cuda_backend.rs must find libtorch's CUDA
    // backend loaded rather than accept a CPU-only libtorch.
    std::env::set_var("AVP_REQUIRE_CUDA_LIBTORCH", "1");
    // Set-up installed python3, zarr and QEMU and the firmware is built: a test that would
    // skip for want of one fails instead (avp-testkit), so CI cannot pass without running it.
    std::env::set_var("AVP_REQUIRE_TOOLS", "1");
    cargo(root, &["test", "--workspace"])?;
    fuzz::smoke(root)?;
    report_kernels_not_run();
    Ok(())
}

/// Kernels that only other CPUs can run are named, so a green run on this machine does not
/// read as having tested them. Detected as the kernels themselves detect them.
fn report_kernels_not_run() {
    let missing = kernels_not_run();
    if missing.is_empty() {
        println!("every CPU kernel ran on this machine");
    }
    for (feature, what) in missing {
        println!("NOT RUN on this machine (the CPU lacks {feature}): {what}");
    }
}

#[cfg(target_arch = "x86_64")]
fn kernels_not_run() -> Vec<(&'static str, &'static str)> {
    use std::arch::is_x86_feature_detected as has;
    [
        (
            has!("avx512f"),
            "avx512f",
            "AVX-512 kernels (native U-Net, point-cloud sampling)",
        ),
        (
            has!("avx512bf16"),
            "avx512bf16",
            "bf16 kernels (native U-Net, `--precision bf16`)",
        ),
        (
            has!("avx2"),
            "avx2",
            "AVX2 kernels (native U-Net int8/f32, point-cloud sampling)",
        ),
    ]
    .into_iter()
    .filter(|(present, ..)| !present)
    .map(|(_, feature, what)| (feature, what))
    .collect()
}

#[cfg(not(target_arch = "x86_64"))]
fn kernels_not_run() -> Vec<(&'static str, &'static str)> {
    vec![(
        "x86_64",
        "every SIMD kernel (native U-Net, point-cloud sampling)",
    )]
}
