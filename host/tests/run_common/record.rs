//! `avp record` driven as a child process: keys on its standard input, its standard error
//! read line by line (the status line, rewritten after each carriage return, as a line of its
//! own: it is how a test sees an episode's progress), and a rig of the bench's MCU (audio on a
//! pty), a replay buffer of point clouds and the emulated NUC.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// How long a test waits for `avp record` to reach a state: generous, for a loaded machine.
const DEADLINE: Duration = Duration::from_secs(30);

/// A running `avp record`.
pub struct Recording {
    child: Child,
    stdin: ChildStdin,
    stderr: mpsc::Receiver<String>,
}

impl Recording {
    pub fn start(config: &Path, extra: &[&str]) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_avp"))
            .args(["record", "--config"])
            .arg(config)
            .args(extra)
            // "episode N saved": what the recording reports finished.
            .env("AVP_LOG", "warn,avp_host::run::record=info")
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stdin = child.stdin.take().unwrap();
        let (tx, stderr) = mpsc::channel();
        let err = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            let mut err = BufReader::new(err);
            let mut line = Vec::new();
            while let Ok(buf) = err.fill_buf() {
                if buf.is_empty() {
                    break;
                }
                let n = buf.len();
                for &b in buf {
                    if b != b'\r' && b != b'\n' {
                        line.push(b);
                    } else if !line.is_empty() {
                        if tx
                            .send(String::from_utf8_lossy(&line).into_owned())
                            .is_err()
                        {
                            return;
                        }
                        line.clear();
                    }
                }
                err.consume(n);
            }
            if !line.is_empty() {
                let _ = tx.send(String::from_utf8_lossy(&line).into_owned());
            }
        });
        let r = Self {
            child,
            stdin,
            stderr,
        };
        r.wait_for("recording into");
        r
    }

    /// Reads standard error up to the first line containing `needle`; that line.
    pub fn wait_for(&self, needle: &str) -> String {
        self.wait_for_line(|l| l.contains(needle))
            .unwrap_or_else(|| panic!("`avp record` never said {needle:?}"))
    }

    /// Reads standard error until the status line reports episode `episode` at `at_least`
    /// steps or more; the steps it reported.
    pub fn wait_for_steps(&self, episode: usize, at_least: usize) -> usize {
        let mut steps = 0;
        self.wait_for_line(|l| {
            steps = status_steps(l, episode).unwrap_or(0);
            steps >= at_least
        })
        .unwrap_or_else(|| panic!("`avp record` never had {at_least} steps in episode {episode}"));
        steps
    }

    fn wait_for_line(&self, mut f: impl FnMut(&str) -> bool) -> Option<String> {
        let deadline = Instant::now() + DEADLINE;
        loop {
            let left = deadline.checked_duration_since(Instant::now())?;
            let line = self.stderr.recv_timeout(left).ok()?;
            if f(&line) {
                return Some(line);
            }
        }
    }

    /// Its exit code once it has exited, and every line of standard error that `wait_for`
    /// did not consume.
    pub fn exit_and_lines(self) -> (i32, Vec<String>) {
        let Self { child, stderr, .. } = self;
        let rest = Self::exit_code_of(child);
        (rest, stderr.iter().collect())
    }

    pub fn key(&mut self, line: &str) {
        writeln!(self.stdin, "{line}").unwrap();
        self.stdin.flush().unwrap();
    }

    pub fn exit_code(self) -> i32 {
        Self::exit_code_of(self.child)
    }

    fn exit_code_of(mut child: Child) -> i32 {
        let deadline = Instant::now() + DEADLINE;
        loop {
            if let Some(status) = child.try_wait().unwrap() {
                return status.code().unwrap_or(-1);
            }
            assert!(Instant::now() < deadline, "`avp record` did not exit");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on the child we spawned.
        unsafe { libc::kill(self.child.id() as i32, sig) };
    }
}

/// The steps of episode `episode` in a status line ("recording: episode 2 at 7 steps | …").
fn status_steps(line: &str, episode: usize) -> Option<usize> {
    let rest = line.strip_prefix("recording: episode ")?;
    let (e, rest) = rest.split_once(" at ")?;
    let (k, _) = rest.split_once(" steps")?;
    (e.parse() == Ok(episode)).then(|| k.parse().ok())?
}

/// What `avp record` records from, and where to.
pub struct Rig {
    pub dir: tempfile::TempDir,
    pub config: PathBuf,
    pub store: PathBuf,
    _bench: avp_emulators::mcu::Harness,
    _nuc: avp_emulators::nuc::EmulatedNuc<avp_emulators::nuc::FirstOrderRobot>,
}

/// A rig recording 32-point clouds into `demos.zarr`, task `pour`.
pub fn rig() -> Rig {
    let dir = tempfile::tempdir().unwrap();
    let clouds = dir.path().join("clouds.zarr");
    super::cloud_store(&clouds, 32, 20);
    let bench = super::bench();
    let nuc = super::nuc();
    let store = dir.path().join("demos.zarr");
    let cloud = format!(
        "source = \"replay\"\nn_points = 32\n[point_cloud.replay]\nstore = {:?}\n",
        clouds.display().to_string()
    );
    let record = format!(
        "[record]\nstore = {:?}\ntask = \"pour\"\ncontainer = \"cup_i\"\n",
        store.display().to_string()
    );
    let config = super::config(
        dir.path(),
        None,
        bench.path(),
        &cloud,
        nuc.local_addr(),
        &record,
    );
    tolerate_stalls(&config);
    Rig {
        dir,
        config,
        store,
        _bench: bench,
        _nuc: nuc,
    }
}

/// Gives every sensor of the config file at `path` a watchdog age of 2 s. A loaded test machine
/// can stall `avp record`'s loop past the 50 ms robot-state age, and a stale sensor discards
/// the episode being recorded (as it should); these tests are about episode boundaries, and the
/// watchdog's ages are `run_watchdog.rs`'s.
fn tolerate_stalls(path: &Path) {
    let mut config: toml::Table = std::fs::read_to_string(path).unwrap().parse().unwrap();
    for sensor in ["audio", "point_cloud", "robot"] {
        let table = config[sensor].as_table_mut().unwrap();
        table.insert("max_age_s".into(), toml::Value::Float(2.0));
    }
    std::fs::write(path, config.to_string()).unwrap();
}
