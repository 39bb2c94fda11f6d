//! Bad input: a one-line error on stderr and exit code 2.

use std::process::Command;

fn run(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_avp-hil"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn assert_bad_input(args: &[&str], needle: &str) {
    let (code, _, err) = run(args);
    assert_eq!(code, 2, "{args:?}: exit {code}, stderr {err}");
    assert_eq!(
        err.trim_end().lines().count(),
        1,
        "{args:?}: not one line: {err}"
    );
    assert!(err.contains(needle), "{args:?}: {err}");
}

#[test]
fn bad_input_exits_2_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.zarr");
    let out = out.to_str().unwrap();
    assert_bad_input(
        &[
            "collect",
            "--task",
            "juggle",
            "--episodes",
            "1",
            "--out",
            out,
        ],
        "unknown task",
    );
    assert_bad_input(
        &[
            "collect",
            "--task",
            "pour",
            "--container",
            "vi",
            "--episodes",
            "1",
            "--out",
            out,
        ],
        "unknown container",
    );
    assert_bad_input(
        &["collect", "--task", "pour", "--episodes", "0", "--out", out],
        "at least 1",
    );
    assert_bad_input(
        &[
            "collect",
            "--task",
            "pour",
            "--episodes",
            "1",
            "--out",
            "/proc/nope/x.zarr",
        ],
        "/proc/nope",
    );
    assert_bad_input(
        &[
            "collect",
            "--task",
            "pour",
            "--episodes",
            "1",
            "--out",
            "/proc/x.zarr",
        ],
        "cannot write",
    );
    let existing = dir.path().join("existing.zarr");
    std::fs::create_dir(&existing).unwrap();
    std::fs::write(existing.join(".zgroup"), "{\"zarr_format\": 2}").unwrap();
    assert_bad_input(
        &[
            "collect",
            "--task",
            "cabinet",
            "--episodes",
            "1",
            "--out",
            existing.to_str().unwrap(),
        ],
        "--overwrite",
    );
    assert_bad_input(
        &[
            "render",
            dir.path().join("none.zarr").to_str().unwrap(),
            "--out",
            out,
        ],
        "none.zarr",
    );
    assert_bad_input(&["bench", "warp"], "unknown benchmark");
    assert_bad_input(&["frobnicate"], "frobnicate");
}

#[test]
fn help_exits_0() {
    let (code, out, _) = run(&["--help"]);
    assert_eq!(code, 0);
    assert!(out.contains("collect") && out.contains("render"));
}
