//! Shared by the kill tests of `avp-hil collect` (hil/tests/crash_safety.rs) and of `avp record`
//! and `avp train` (host/tests/crash_safety.rs): kill points, what a kill left, snapshots of the
//! published episodes, Diffusion Policy's own checks run by Python's zarr; and what the CLIs
//! must do with hostile input.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use avp_dataset::{Episode, EpisodeMeta, ReplayBuffer};

pub use avp_protocol::rng::SplitMix64;

/// Kills per writer: `AVP_KILL_POINTS` (a soak, e.g. 200), else `default`.
pub fn kill_points(default: usize) -> usize {
    std::env::var("AVP_KILL_POINTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// SIGKILL `child` (std's `kill` is SIGKILL on Unix) and reap it; true if it was still running.
pub fn kill(child: &mut Child) -> bool {
    let running = child.try_wait().ok().flatten().is_none();
    let _ = child.kill();
    let _ = child.wait();
    running
}

/// Wait for `child` to exit, at most `limit`; its exit code (None: killed by us at the limit).
pub fn wait(child: &mut Child, limit: Duration) -> Option<i32> {
    let deadline = Instant::now() + limit;
    while Instant::now() < deadline {
        if let Some(status) = child.try_wait().unwrap() {
            return status.code();
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    kill(child);
    None
}

/// `path.partial`, where the writer works.
pub fn partial(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".partial");
    PathBuf::from(s)
}

/// Where a kill landed, judged from what it left in the partial store.
#[derive(Debug, Default, Clone, Copy)]
pub struct Landings {
    /// Kills in total.
    pub kills: usize,
    /// A staged file was there: the kill came between writing a file and renaming it.
    pub mid_file: usize,
    /// Rows past the published ends: the kill came inside an append.
    pub mid_append: usize,
}

impl Landings {
    pub fn record(&mut self, store: &Path) {
        self.kills += 1;
        let p = partial(store);
        let staged = std::fs::read_dir(p.join(".avp-tmp"))
            .map(|d| d.count() > 0)
            .unwrap_or(false);
        self.mid_file += usize::from(staged);
        self.mid_append += usize::from(rows(&p, "data/state") > published_steps(&p));
    }
}

/// The row count an array's `.zarray` declares (0 without one).
fn rows(store: &Path, array: &str) -> u64 {
    std::fs::read_to_string(store.join(array).join(".zarray"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["shape"][0].as_u64())
        .unwrap_or(0)
}

fn published_steps(store: &Path) -> u64 {
    ReplayBuffer::open(store).map_or(0, |b| b.n_steps() as u64)
}

/// Every published episode of a store, all arrays and records.
pub type Snapshot = Vec<(Episode, Option<EpisodeMeta>)>;

/// Read every published episode of the store at `path` (it must open).
pub fn snapshot(path: &Path) -> Snapshot {
    let buf = ReplayBuffer::open(path)
        .unwrap_or_else(|e| panic!("{}: does not open after a kill: {e}", path.display()));
    (0..buf.n_episodes())
        .map(|i| {
            let ep = buf
                .read_episode(i)
                .unwrap_or_else(|e| panic!("{}: episode {i} unreadable: {e}", path.display()));
            (ep, buf.episode_meta(i).cloned())
        })
        .collect()
}

/// `now` keeps every episode of `before`, array for array (NaN outcomes compare equal).
pub fn assert_keeps(before: &Snapshot, now: &Snapshot, what: &str) {
    assert!(
        now.len() >= before.len(),
        "{what}: {} episodes published before, {} now",
        before.len(),
        now.len()
    );
    for (i, (b, n)) in before.iter().zip(now).enumerate() {
        assert!(b.0 == n.0, "{what}: episode {i} changed");
        assert_eq!(
            format!("{:?}", b.1),
            format!("{:?}", n.1),
            "{what}: records of episode {i} changed"
        );
    }
}

/// Diffusion Policy's `ReplayBuffer` checks through Python's zarr: ends int64 and increasing,
/// every data array as long as the last end (`finished`; an interrupted store may hold rows
/// of an unpublished episode beyond it), and the published states sum as our reader says.
pub fn assert_dp_layout(path: &Path, finished: bool) {
    let Some(python) = avp_testkit::python_with_zarr("the Python ReplayBuffer check") else {
        return;
    };
    let script = r#"
import sys, zarr, numpy as np
root = zarr.open(sys.argv[1], mode="r")
ends = root["meta"]["episode_ends"][:]
assert ends.dtype == np.int64 and (np.diff(ends) > 0).all() and ends[0] > 0, ends
for k in root["data"].array_keys():
    n = root["data"][k].shape[0]
    assert n == ends[-1] or (sys.argv[2] == "partial" and n > ends[-1]), (k, n, ends[-1])
print(float(np.asarray(root["data"]["state"][:ends[-1]], dtype=np.float64).sum()))
"#;
    let out = Command::new(&python)
        .arg("-c")
        .arg(script)
        .arg(path)
        .arg(if finished { "finished" } else { "partial" })
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}: Python's zarr refused it: {}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let sum: f64 = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
    let buf = ReplayBuffer::open(path).unwrap();
    let ours: f64 = buf
        .read_state(0..buf.n_steps())
        .unwrap()
        .iter()
        .map(|&v| f64::from(v))
        .sum();
    assert!(
        (sum - ours).abs() <= 1e-6 * ours.abs().max(1.0),
        "{sum} vs {ours}"
    );
}

/// A command refused bad input as the CLIs must: exit code 2 and one line on standard error.
pub fn assert_bad_input(out: &std::process::Output, what: &str) -> String {
    let err = String::from_utf8_lossy(&out.stderr).trim_end().to_string();
    assert_eq!(out.status.code(), Some(2), "{what}: {err}");
    assert_eq!(err.lines().count(), 1, "{what}: not one line: {err}");
    assert!(!err.contains("panicked"), "{what}: {err}");
    err
}

/// Set `key` of the `.zarray` of `array` in the store at `store` to `value`.
pub fn edit_zarray(store: &Path, array: &str, key: &str, value: serde_json::Value) {
    let file = store.join(array).join(".zarray");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    v[key] = value;
    std::fs::write(&file, v.to_string()).unwrap();
}
