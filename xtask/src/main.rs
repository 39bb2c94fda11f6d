//! `cargo xtask <command>`: set-up and orchestration for avp.
//!
//! Deliberately light: it must build on a fresh machine before libtorch, QEMU or the
//! embedded target exist, because installing them is its first job. Its one dependency is
//! `object` (pure Rust, reading ELF files).

mod bench_mcu;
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
  demo     set up, build, and run the main job on the emulated robot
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
    let result = match args.first().map(String::as_str) {
        Some("setup") => setup::run(&root()),
        Some("demo") => setup::run(&root()).and_then(|()| demo(&root())),
        Some("test") => setup::run(&root()).and_then(|()| test(&root())),
        Some("firmware") => firmware(&root()),
        Some("bench-mcu") => bench_mcu::run(&root()),
        Some("flash") => match flash::parse(&args[1..]) {
            Some(to) => flash::run(&root(), to),
            None => {
                eprint!("{USAGE}");
                return ExitCode::from(2);
            }
        },
        Some("-h" | "--help") => {
            print!("{USAGE}");
            return ExitCode::SUCCESS;
        }
        _ => {
            eprint!("{USAGE}");
            return ExitCode::from(2);
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("xtask: {e}");
            ExitCode::FAILURE
        }
    }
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

/// The committed demo policy (see its README for how it was made).
const DEMO_POLICY: &str = "assets/policy/pour_small";
/// Held-out episode seed of the demo (the policy was trained on seed 0's episodes).
const DEMO_SEED: &str = "100";

/// One pouring episode on the emulated robot through `avp run`, then its picture.
fn demo(root: &Path) -> Result {
    cargo(
        root,
        &[
            "build",
            "--release",
            "--package",
            "avp-host",
            "--package",
            "avp-hil",
            "--bins",
        ],
    )?;
    let bin = |name: &str| root.join("target/release").join(name);
    let (avp, hil) = (bin("avp"), bin("avp-hil"));
    let out = root.join("target/demo");
    // A fresh folder: the run's files are the demo's output.
    let _ = std::fs::remove_dir_all(&out);
    eprintln!(
        "\n== one pouring episode (container i, seed {DEMO_SEED}): emulated MCU on a pty, \
         emulated NUC over UDP, simulated pouring, `avp run` with {DEMO_POLICY} =="
    );
    let text = |p: &Path| p.to_str().map(str::to_owned).ok_or("non-UTF-8 path");
    let (out_s, hil_s, avp_s) = (text(&out)?, text(&hil)?, text(&avp)?);
    let json = format!("{out_s}/eval.jsonl");
    run_in(
        root,
        &hil_s,
        &[
            "eval",
            "--task",
            "pour",
            "--container",
            "i",
            "--policy",
            DEMO_POLICY,
            "--episodes",
            "1",
            "--seed",
            DEMO_SEED,
            "--realtime",
            "--out",
            &out_s,
            "--json",
            &json,
        ],
    )?;
    let name = Path::new(DEMO_POLICY)
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or("bad demo policy path")?;
    let log = format!("{out_s}/{name}-i-0/run.jsonl");
    eprintln!("\n== the episode, drawn from its run log ==");
    run_in(root, &avp_s, &["run", "--plot", &log, "--out", &out_s])?;
    eprintln!("per-episode JSON: {json}; run log: {log}");
    Ok(())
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
    cargo(root, &["test", "--workspace"])?;
    fuzz::smoke(root)
}
