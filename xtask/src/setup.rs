//! `cargo xtask setup`: installs what is missing, and does nothing slow when nothing is.
//!
//! - the `thumbv7em-none-eabihf` Rust target (edge firmware),
//! - Debian packages (QEMU for the emulated MCU, ALSA and udev headers for cpal and serialport),
//! - a per-user Python environment with PyPI `torch==2.11.0` under `~/.cache/avp/`, shared by
//!   every clone on the machine; `.cache/libtorch` in the clone links to its `torch` folder,
//!   which `.cargo/config.toml` hands to tch's build script.

use crate::{run_in, Result};
use std::path::{Path, PathBuf};
use std::process::Command;

pub const MCU_TARGET: &str = "thumbv7em-none-eabihf";
const DEBIAN_PACKAGES: &[&str] = &[
    "qemu-system-arm",
    "libasound2-dev",
    "libudev-dev",
    "pkg-config",
];
const REQUIREMENTS: &str = include_str!("../python-requirements.txt");
const VENV_NAME: &str = "py-torch-2.11.0";

pub fn run(root: &Path) -> Result {
    rust_target()?;
    debian_packages()?;
    let venv = python_env()?;
    link_libtorch(root, &venv)
}

fn rust_target() -> Result {
    let out = Command::new("rustup")
        .args(["target", "list", "--installed"])
        .output()
        .map_err(|e| format!("rustup not found ({e}); install Rust with rustup"))?;
    if String::from_utf8_lossy(&out.stdout)
        .lines()
        .any(|l| l.trim() == MCU_TARGET)
    {
        return Ok(());
    }
    run_in(Path::new("."), "rustup", &["target", "add", MCU_TARGET])
}

fn debian_packages() -> Result {
    let missing: Vec<&str> = DEBIAN_PACKAGES
        .iter()
        .copied()
        .filter(|p| !dpkg_installed(p))
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    if which("apt-get").is_none() {
        return Err(format!(
            "missing system packages {missing:?} and no apt-get to install them"
        ));
    }
    let sudo = !is_root();
    let apt = |args: &[&str]| -> Result {
        let mut full: Vec<&str> = if sudo { vec!["apt-get"] } else { vec![] };
        full.extend_from_slice(args);
        let program = if sudo { "sudo" } else { "apt-get" };
        run_in(Path::new("."), program, &full)
    };
    std::env::set_var("DEBIAN_FRONTEND", "noninteractive");
    apt(&["update", "-qq"])?;
    let mut install = vec!["install", "-y", "-qq", "--no-install-recommends"];
    install.extend(missing);
    apt(&install)
}

fn dpkg_installed(package: &str) -> bool {
    Command::new("dpkg-query")
        .args(["-W", "-f=${Status}", package])
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).contains("install ok installed"))
        .unwrap_or(false)
}

fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
        .unwrap_or(false)
}

fn which(program: &str) -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|p| p.join(program))
            .find(|p| p.is_file())
    })
}

/// `$AVP_CACHE`, else `$XDG_CACHE_HOME/avp`, else `~/.cache/avp`.
pub fn cache_dir() -> Result<PathBuf> {
    if let Some(dir) = std::env::var_os("AVP_CACHE") {
        return Ok(dir.into());
    }
    if let Some(dir) = std::env::var_os("XDG_CACHE_HOME") {
        return Ok(Path::new(&dir).join("avp"));
    }
    let home = std::env::var_os("HOME").ok_or("HOME is not set; set AVP_CACHE")?;
    Ok(Path::new(&home).join(".cache/avp"))
}

/// The shared venv; (re)installs only when the requirements changed since the last install.
fn python_env() -> Result<PathBuf> {
    let cache = cache_dir()?;
    let venv = cache.join(VENV_NAME);
    let stamp = venv.join(".avp-requirements");
    if std::fs::read_to_string(&stamp).ok().as_deref() == Some(REQUIREMENTS) {
        return Ok(venv);
    }
    std::fs::create_dir_all(&cache)
        .map_err(|e| format!("cannot create {}: {e}", cache.display()))?;
    if !venv.join("bin/python").exists() {
        let python = which("python3").ok_or("python3 not found; install Python 3.9+")?;
        let venv_str = venv.to_str().ok_or("non-UTF-8 cache path")?;
        run_in(
            &cache,
            python.to_str().ok_or("non-UTF-8 path")?,
            &["-m", "venv", venv_str],
        )?;
    }
    let requirements = cache.join("requirements.txt");
    std::fs::write(&requirements, REQUIREMENTS).map_err(|e| e.to_string())?;
    let py = venv.join("bin/python");
    let py = py.to_str().ok_or("non-UTF-8 cache path")?;
    let req = requirements.to_str().ok_or("non-UTF-8 cache path")?;
    eprintln!(
        "installing the Python environment (libtorch ~4 GB) into {}",
        venv.display()
    );
    run_in(
        &cache,
        py,
        &[
            "-m",
            "pip",
            "install",
            "-q",
            "--disable-pip-version-check",
            // A cached copy of the wheels would double the ~4 GB on disk.
            "--no-cache-dir",
            "-r",
            req,
        ],
    )?;
    // Written last: an interrupted install is retried next time.
    std::fs::write(&stamp, REQUIREMENTS).map_err(|e| e.to_string())?;
    Ok(venv)
}

fn link_libtorch(root: &Path, venv: &Path) -> Result {
    let out = Command::new(venv.join("bin/python"))
        .args([
            "-c",
            "import os, torch; print(os.path.dirname(torch.__file__))",
        ])
        .output()
        .map_err(|e| format!("cannot run the venv's python: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "torch does not import: {}",
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    let torch_dir = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
    let link = root.join(".cache/libtorch");
    if std::fs::read_link(&link).ok().as_deref() == Some(torch_dir.as_path()) {
        return Ok(());
    }
    std::fs::create_dir_all(root.join(".cache")).map_err(|e| e.to_string())?;
    let _ = std::fs::remove_file(&link);
    std::os::unix::fs::symlink(&torch_dir, &link)
        .map_err(|e| format!("cannot link {}: {e}", link.display()))
}
