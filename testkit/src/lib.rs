//! Test support: finds the external programs that tests prove our files and peers against
//! (python3, Python's `zarr`, QEMU), refuses to let a test skip where they are required, waits
//! for states under a deadline, and edits the files hostile-input tests damage.
//!
//! A test that needs one asks for it here; when it is missing the test is skipped with a
//! `SKIPPED` line, unless [`REQUIRE_TOOLS`] is set (as `cargo xtask test` does after its
//! set-up installed them all), in which case the test fails: CI cannot pass without running it.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// Set to `1` to turn every skip for a missing program into a failure.
pub const REQUIRE_TOOLS: &str = "AVP_REQUIRE_TOOLS";

/// Whether missing programs are failures (see [`REQUIRE_TOOLS`]).
pub fn tools_required() -> bool {
    std::env::var(REQUIRE_TOOLS).is_ok_and(|v| v == "1")
}

/// Reports that `test` cannot run because `missing` is absent: a `SKIPPED` line, or a panic
/// when tools are required.
pub fn skip(test: &str, missing: &str) {
    skip_or_fail(tools_required(), test, missing);
}

fn skip_or_fail(required: bool, test: &str, missing: &str) {
    assert!(
        !required,
        "{test} needs {missing}, which `cargo xtask setup` installs ({REQUIRE_TOOLS}=1 forbids skipping)"
    );
    println!("SKIPPED {test}: {missing} not found");
}

/// `python3` on PATH, for `test`.
pub fn python3(test: &str) -> Option<PathBuf> {
    found(
        test,
        "python3",
        runs(Path::new("python3"), &["--version"]).then(|| "python3".into()),
    )
}

/// A Python that can `import zarr, numpy`: `$AVP_PYTHON`, then the project's venvs under
/// `~/.cache/avp/`, then `python3`, for `test`.
pub fn python_with_zarr(test: &str) -> Option<PathBuf> {
    let home = std::env::var("HOME").unwrap_or_default();
    let candidates = std::env::var("AVP_PYTHON").ok().into_iter().chain([
        format!("{home}/.cache/avp/fixtures-venv/bin/python"),
        format!("{home}/.cache/avp/py-torch-2.11.0/bin/python"),
        "python3".into(),
    ]);
    let python = candidates
        .map(PathBuf::from)
        .find(|py| runs(py, &["-c", "import zarr, numpy"]));
    found(test, "a Python with `zarr` (set AVP_PYTHON)", python)
}

/// `qemu-system-arm` on PATH and the QEMU board's firmware ELF at `firmware`, for `test`.
pub fn qemu_with_firmware(test: &str, firmware: &Path) -> Option<PathBuf> {
    let qemu = std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default())
        .map(|dir| dir.join("qemu-system-arm"))
        .find(|p| p.is_file());
    let missing = format!(
        "qemu-system-arm and {} (`cargo xtask firmware`)",
        firmware.display()
    );
    found(test, &missing, qemu.filter(|_| firmware.is_file()))
}

/// Copies the directory tree `from` to `to` (files and folders only), e.g. to snapshot a store
/// before a test damages it.
pub fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

/// The error's message, after asserting it is one line (how every bad input must be answered).
pub fn one_line(e: &impl std::fmt::Display) -> String {
    let s = e.to_string();
    assert!(!s.contains('\n'), "not one line: {s:?}");
    s
}

/// Rewrites the JSON file `file` through `f`, e.g. to damage a store's `.zarray` or a manifest.
pub fn edit_json(file: &Path, f: impl Fn(&mut serde_json::Value)) {
    let text = std::fs::read_to_string(file).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    f(&mut v);
    std::fs::write(file, v.to_string()).unwrap();
}

/// Waits up to `timeout` for `f` to hold, polling every 200 µs; whether it did. Tests wait for
/// a state like this instead of sleeping and then asserting it.
pub fn wait_until(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    loop {
        if f() {
            return true;
        }
        if Instant::now() >= deadline {
            return false;
        }
        std::thread::sleep(Duration::from_micros(200));
    }
}

fn found(test: &str, missing: &str, program: Option<PathBuf>) -> Option<PathBuf> {
    if program.is_none() {
        skip(test, missing);
    }
    program
}

fn runs(program: &Path, args: &[&str]) -> bool {
    Command::new(program)
        .args(args)
        .output()
        .is_ok_and(|o| o.status.success())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_program_skips_or_fails_as_required() {
        skip_or_fail(false, "t", "nothing");
        let refused = std::panic::catch_unwind(|| skip_or_fail(true, "t", "nothing"));
        assert!(
            refused.is_err(),
            "a required program's absence must fail the test"
        );
    }

    #[test]
    fn copying_keeps_the_tree() {
        let dir = std::env::temp_dir().join(format!("avp-testkit-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("a/b")).unwrap();
        std::fs::write(dir.join("a/b/c"), b"xyz").unwrap();
        copy_tree(&dir.join("a"), &dir.join("copy"));
        assert_eq!(std::fs::read(dir.join("copy/b/c")).unwrap(), b"xyz");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
