//! `avp record` end to end: the binary, the bench's MCU on a pty for audio, a replay buffer
//! for point clouds, the emulated NUC streaming state. Enter starts the next episode, `q`
//! finishes; Ctrl-C (and even SIGKILL) keeps every finished episode.

mod run_common;

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use avp_models::dataset::ReplayBuffer;

struct Recording {
    child: Child,
    stdin: ChildStdin,
    stderr: mpsc::Receiver<String>,
}

impl Recording {
    fn start(config: &Path, extra: &[&str]) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_avp"))
            .args(["record", "--quiet", "--config"])
            .arg(config)
            .args(extra)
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

    fn wait_for(&self, needle: &str) -> String {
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

    fn key(&mut self, line: &str) {
        writeln!(self.stdin, "{line}").unwrap();
        self.stdin.flush().unwrap();
    }

    fn exit_code(mut self) -> i32 {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status.code().unwrap_or(-1);
            }
            assert!(Instant::now() < deadline, "`avp record` did not exit");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on the child we spawned.
        unsafe { libc::kill(self.child.id() as i32, sig) };
    }
}

struct Rig {
    dir: tempfile::TempDir,
    config: PathBuf,
    store: PathBuf,
    _bench: avp_hil::mcu::Bench,
    _nuc: avp_hil::nuc::EmulatedNuc<avp_hil::nuc::FirstOrderRobot>,
}

fn rig() -> Rig {
    let dir = tempfile::tempdir().unwrap();
    let clouds = dir.path().join("clouds.zarr");
    run_common::cloud_store(&clouds, 32, 20);
    let bench = run_common::bench();
    let nuc = run_common::nuc();
    let store = dir.path().join("demos.zarr");
    let cloud = format!(
        "source = \"replay\"\nn_points = 32\n[point_cloud.replay]\nstore = {:?}\n",
        clouds.display().to_string()
    );
    let record = format!(
        "[record]\nstore = {:?}\ntask = \"pour\"\ncontainer = \"cup_i\"\n",
        store.display().to_string()
    );
    let config = run_common::config(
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

fn check_store(path: &Path, episodes: usize) -> ReplayBuffer {
    let buf = ReplayBuffer::open(path).unwrap();
    assert_eq!(
        buf.n_episodes(),
        episodes,
        "episode ends {:?}",
        buf.episode_ends()
    );
    assert_eq!(buf.n_points(), 32);
    for i in 0..episodes {
        let rows = buf.episode_range(i).unwrap();
        assert!(rows.len() >= 5, "episode {i} has {} steps", rows.len());
        let state = buf.read_state(rows.clone()).unwrap();
        let action = buf.read_action(rows.clone()).unwrap();
        // Kinesthetic teaching: the action is the next measured pose.
        assert_eq!(&action[..10 * (rows.len() - 1)], &state[10..]);
        assert!((state[0] - run_common::START[0] as f32).abs() < 1e-3);
        let mel = buf.read_audio_mel(rows.clone()).unwrap();
        assert!(mel.iter().any(|&q| q > 0), "audio frames recorded");
        let cloud = buf.read_point_cloud(rows).unwrap();
        assert!(cloud.iter().all(|v| v.is_finite()));
        assert_eq!(buf.episode_meta(i).unwrap().task, "pour");
    }
    buf
}

#[test]
fn enter_starts_the_next_episode_and_q_finishes() {
    let rig = rig();
    let mut rec = Recording::start(&rig.config, &[]);
    // Time the first episode from its first step (sensors may take a while to come up).
    rec.wait_for("episode 1 started");
    std::thread::sleep(Duration::from_millis(1200));
    rec.key("");
    std::thread::sleep(Duration::from_millis(1000));
    rec.key("q");
    let done = rec.wait_for("episodes (");
    assert_eq!(rec.exit_code(), 0);
    assert!(done.contains("holds 2 episodes"), "{done}");
    let buf = check_store(&rig.store, 2);
    let first = buf.episode_range(0).unwrap().len();
    assert!(
        (9..=14).contains(&first),
        "about 1.2 s at 10 Hz: {first} steps"
    );
    drop(rig.dir);
}

#[test]
fn ctrl_c_keeps_the_finished_episodes() {
    let rig = rig();
    let mut rec = Recording::start(&rig.config, &[]);
    std::thread::sleep(Duration::from_millis(1000));
    rec.key("");
    std::thread::sleep(Duration::from_millis(800));
    rec.signal(libc::SIGINT);
    let done = rec.wait_for("interrupted");
    assert_eq!(rec.exit_code(), 0);
    assert!(done.contains("1 finished episodes"), "{done}");
    check_store(&rig.store, 1);
}

#[test]
fn a_killed_recording_is_resumed_with_its_finished_episodes() {
    let rig = rig();
    let mut rec = Recording::start(&rig.config, &[]);
    std::thread::sleep(Duration::from_millis(1000));
    rec.key("");
    std::thread::sleep(Duration::from_millis(600));
    rec.signal(libc::SIGKILL);
    assert_eq!(rec.exit_code(), -1);
    let mut partial = rig.store.clone().into_os_string();
    partial.push(".partial");
    assert!(Path::new(&partial).exists() && !rig.store.exists());
    // The next session resumes the interrupted store and adds to it.
    let rec = Recording::start(&rig.config, &["--duration", "1.0"]);
    let done = rec.wait_for("episodes (");
    assert_eq!(rec.exit_code(), 0);
    assert!(done.contains("holds 2 episodes (1 new"), "{done}");
    check_store(&rig.store, 2);
}
