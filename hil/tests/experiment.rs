//! `avp-hil experiment --quick`: every table comes out with its rows and columns, and a run
//! killed part-way continues where it stopped, skipping (and keeping) the finished cells.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, SystemTime};

use avp_testkit::wait_until;

fn experiment(out: &Path, seeds: &str) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_avp-hil"));
    c.args([
        "experiment",
        "--quick",
        "--task",
        "all",
        "--seeds",
        seeds,
        "--threads",
        "2",
    ])
    .arg("--out")
    .arg(out);
    c
}

/// Finished cells: file name → (bytes, modification time).
fn finished_cells(out: &Path) -> BTreeMap<String, (Vec<u8>, SystemTime)> {
    let Ok(dir) = std::fs::read_dir(out.join("cells")) else {
        return BTreeMap::new();
    };
    dir.filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().ends_with(".json"))
        .map(|e| {
            let meta = e.metadata().unwrap();
            (
                e.file_name().to_string_lossy().into_owned(),
                (std::fs::read(e.path()).unwrap(), meta.modified().unwrap()),
            )
        })
        .collect()
}

/// Rows of a CSV (header excluded) and its header's column count.
fn csv_shape(path: &Path) -> (usize, usize) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let columns = lines.next().unwrap().split(',').count();
    for (k, line) in text.lines().enumerate().skip(1) {
        assert_eq!(
            line.split(',').count(),
            columns,
            "{}: row {k}",
            path.display()
        );
    }
    (lines.count(), columns)
}

#[test]
fn a_killed_quick_run_resumes_and_writes_every_table() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");

    // Kill the first sitting once a few cells (the collections and a training) are done.
    let mut child = experiment(&out, "1")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let started = wait_until(Duration::from_secs(600), || finished_cells(&out).len() >= 4);
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(started, "four cells finished within 10 minutes");
    let before = finished_cells(&out);

    let done = experiment(&out, "1").output().unwrap();
    let stdout = String::from_utf8_lossy(&done.stdout);
    assert!(
        done.status.success(),
        "resumed run failed: {}",
        String::from_utf8_lossy(&done.stderr)
    );
    // The plan of a quick run over both tasks with K = 1: 2 collections, 12 trainings, 12
    // evaluations on i, 16 zero-shot evaluations, 8 MI cells.
    let total = 50;
    assert!(
        stdout.contains(&format!(
            "{} cell(s) run, {} already finished and skipped, 0 left",
            total - before.len(),
            before.len()
        )),
        "{stdout}"
    );
    let after = finished_cells(&out);
    assert_eq!(after.len(), total);
    for (name, (bytes, modified)) in &before {
        assert_eq!(&after[name].0, bytes, "{name} rewritten");
        assert_eq!(&after[name].1, modified, "{name} rewritten");
    }

    let tables = std::fs::read_to_string(out.join("tables.md")).unwrap();
    for heading in [
        "## Table I: comparison",
        "## Table II: zero-shot pouring",
        "## Table III: ablations",
        "## Table IV: I(z_t; y) in nats",
    ] {
        assert!(tables.contains(heading), "{heading} missing");
    }
    for method in [
        "| PC ‖ State |",
        "| Audio ‖ PC ‖ State |",
        "| ManiWAV fusion |",
        "| Ours (hierarchical) |",
        "| B-BFM only |",
        "| IMM only |",
    ] {
        assert!(tables.contains(method), "{method} missing");
    }
    assert!(!tables.contains("not all cells finished"));
    // Rows: Table I 4 methods × 2 tasks; II 4 × 4 containers; III 3 × 2; IV 4 × 2.
    for (file, rows) in [
        ("table1.csv", 8),
        ("table2.csv", 16),
        ("table3.csv", 6),
        ("table4.csv", 8),
    ] {
        assert_eq!(csv_shape(&out.join(file)).0, rows, "{file}");
        let svg = out.join(file.replace(".csv", ".svg"));
        assert!(std::fs::read_to_string(&svg).unwrap().starts_with("<svg"));
    }

    // A run folder continues only under the flags it was started with.
    let other = experiment(&out, "2").output().unwrap();
    assert_eq!(other.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&other.stderr);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("another budget"), "{stderr}");
}

#[test]
fn a_run_folder_carried_without_its_stores_and_policies_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let first = dir.path().join("first");
    // The two collections and the first training.
    let ran = experiment(&first, "1")
        .args(["--max-cells", "3"])
        .output()
        .unwrap();
    assert!(
        ran.status.success(),
        "{}",
        String::from_utf8_lossy(&ran.stderr)
    );

    // What a commit carries: the run record and the finished cells, no data/ and no train/.
    let carried = dir.path().join("carried");
    std::fs::create_dir_all(carried.join("cells")).unwrap();
    std::fs::copy(first.join("run.json"), carried.join("run.json")).unwrap();
    let before = finished_cells(&first);
    for name in before.keys() {
        std::fs::copy(
            first.join("cells").join(name),
            carried.join("cells").join(name),
        )
        .unwrap();
    }

    // The next cell evaluates the policy trained in the first folder.
    let next = experiment(&carried, "1")
        .args(["--max-cells", "1"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&next.stderr);
    assert!(next.status.success(), "{stderr}");
    assert!(
        stderr.contains("pour: the demonstrations are not here; collecting them again"),
        "{stderr}"
    );
    assert!(
        stderr.contains("train-pour-pc_state-s0: the policy is not here; training it again"),
        "{stderr}"
    );
    let after = finished_cells(&carried);
    assert!(
        after.contains_key("eval-pour-pc_state-s0-i.json"),
        "{after:?}"
    );
    // The collections were held to their records, not rewritten.
    for name in ["collect-pour.json", "collect-cabinet.json"] {
        assert_eq!(after[name].0, before[name].0, "{name}");
    }
    assert!(carried.join("train/pour-pc_state-s0/policy").exists());
}
