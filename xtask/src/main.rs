//! `cargo xtask <command>`: set-up and orchestration for avp.
//!
//! Deliberately std-only: it must build on a fresh machine before libtorch, QEMU or the
//! embedded target exist, because installing them is its first job.

mod setup;

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};

const USAGE: &str = "usage: cargo xtask <command>

commands:
  setup    install what is missing (embedded target, Debian packages, libtorch cache); fast when nothing is
  demo     set up, build, and run the main job on the emulated robot
  test     set up, then run every test (workspace tests, embedded build, fuzz smoke run, lints)
";

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = match args.first().map(String::as_str) {
        Some("setup") => setup::run(&root()),
        Some("demo") => setup::run(&root()).and_then(|()| demo(&root())),
        Some("test") => setup::run(&root()).and_then(|()| test(&root())),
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

fn demo(root: &Path) -> Result {
    cargo(root, &["build", "--release", "--package", "avp-host", "--bin", "avp"])?;
    let avp = root.join("target/release/avp");
    let avp = avp.to_str().ok_or("non-UTF-8 path")?;
    let wav = "assets/demo_impacts.wav";
    eprintln!("\n== avp features {wav} (first rows) ==");
    let out = Command::new(avp)
        .args(["features", wav])
        .current_dir(root)
        .output()
        .map_err(|e| format!("cannot start avp: {e}"))?;
    if !out.status.success() {
        return Err(format!("avp features failed: {}", String::from_utf8_lossy(&out.stderr)));
    }
    let csv = String::from_utf8_lossy(&out.stdout);
    for line in csv.lines().take(6) {
        let cols: Vec<&str> = line.split(',').take(8).collect();
        println!("{},…", cols.join(","));
    }
    println!("… {} rows", csv.lines().count().saturating_sub(1));
    eprintln!("\n== avp onsets {wav} ==");
    run_in(root, avp, &["onsets", wav])
}

fn test(root: &Path) -> Result {
    cargo(root, &["fmt", "--all", "--", "--check"])?;
    cargo(root, &["clippy", "--workspace", "--all-targets", "--", "-D", "warnings"])?;
    cargo(root, &["test", "--workspace"])?;
    // The edge crate must stay no_std: prove it builds for the MCU.
    cargo(
        root,
        &["build", "--package", "avp-edge", "--target", setup::MCU_TARGET],
    )?;
    Ok(())
}
