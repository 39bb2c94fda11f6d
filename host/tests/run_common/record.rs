//! `avp record` driven as a child process: keys on its standard input, its standard error
//! read line by line, and a rig of the bench's MCU (audio on a pty), a replay buffer of point
//! clouds and the emulated NUC.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// A running `avp record`.
pub struct Recording {
    child: Child,
    stdin: ChildStdin,
    stderr: mpsc::Receiver<String>,
}

impl Recording {
    pub fn start(config: &Path, extra: &[&str]) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_avp"))
            .args(["record", "--quiet", "--config"])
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
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                let _ = tx.send(line);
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

    pub fn wait_for(&self, needle: &str) -> String {
        let deadline = Instant::now() + Duration::from_secs(15);
        while Instant::now() < deadline {
            if let Ok(line) = self.stderr.recv_timeout(Duration::from_millis(100)) {
                if line.contains(needle) {
                    return line;
                }
            }
        }
        panic!("`avp record` never said {needle:?}");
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
        let deadline = Instant::now() + Duration::from_secs(10);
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
    Rig {
        dir,
        config,
        store,
        _bench: bench,
        _nuc: nuc,
    }
}
