//! Real parts for the `avp run` / `avp record` tests: a tiny policy checkpoint saved to a
//! temporary folder, the bench's emulated MCU on a pty, the emulated NUC over UDP, a point
//! cloud server on the simulator's stream, a small replay buffer, and config files.
#![allow(dead_code)]

pub mod record;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use avp_dataset::{Episode, EpisodeMeta, ReplayBufferWriter, Step};
use avp_emulators::faults::FaultSpec;
use avp_emulators::mcu::{Harness, HarnessOptions, Pace};
use avp_emulators::nuc::{EmulatedNuc, FirstOrderRobot, NucConfig};
use avp_host::run::cloud_stream::{spawn_server, StreamCloud};
use avp_protocol::host_time;
use nalgebra::{UnitQuaternion, Vector3};

/// Where the robot starts: inside the default workspace, gripper open, identity orientation.
pub const START: [f64; 3] = [0.5, 0.0, 0.3];

/// One libtorch thread: tests run in parallel on a shared 2-core machine.
pub fn init() {
    avp_models::set_num_threads(1);
}

/// A tiny hierarchical policy with random weights whose actions stay within 5 cm of
/// [`START`] at the identity orientation. Saved under `dir/policy`.
pub fn tiny_policy(dir: &Path) -> PathBuf {
    let [x, y, z] = START.map(|v| v as f32);
    // 10-D action: position, the identity's first two rotation columns, closure.
    let around = [x, y, z, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0];
    let out = dir.join("policy");
    avp_models::fixtures::random_tiny_near(&out, &around, 3).expect("checkpoint saved");
    out
}

/// The emulated MCU on a pty, playing a click every 50 ms over noise, looping, in real time.
pub fn bench() -> Harness {
    let mut pcm = vec![0i16; 16_000];
    let mut seed = 1u32;
    for (i, s) in pcm.iter_mut().enumerate() {
        seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        let noise = ((seed >> 16) as i16) / 64;
        *s = if i % 800 < 40 {
            noise.saturating_mul(40)
        } else {
            noise
        };
    }
    Harness::start(HarnessOptions {
        pcm,
        qemu: false,
        firmware: PathBuf::new(),
        icount: false,
        pace: Pace::Realtime,
        looping: true,
        faults: FaultSpec::default(),
        link: None,
    })
    .expect("bench starts")
}

/// The NUC link key of these tests (what [`config`] writes to `dir/nuc.key`).
pub const TEST_KEY_HEX: &str = "5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a5a";

/// The emulated NUC with a first-order arm at [`START`], keyed with [`TEST_KEY_HEX`].
pub fn nuc() -> EmulatedNuc<FirstOrderRobot> {
    let robot = FirstOrderRobot::new(Vector3::from(START), UnitQuaternion::identity(), 0.0);
    let key = avp_host::robot_link::Psk::parse_hex(TEST_KEY_HEX).unwrap();
    EmulatedNuc::spawn(NucConfig::new(key), robot).expect("NUC binds")
}

/// Writes [`TEST_KEY_HEX`] to `dir/nuc.key` with mode 0600; returns the path.
pub fn key_file(dir: &Path) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let path = dir.join("nuc.key");
    std::fs::write(&path, TEST_KEY_HEX).unwrap();
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
    path
}

/// A simulator stand-in: serves `n` points on the table in front of the robot at 30 Hz on
/// the cloud stream until dropped.
pub struct CloudServer {
    pub addr: std::net::SocketAddr,
    stop: Arc<AtomicBool>,
    feeder: Option<JoinHandle<()>>,
}

impl CloudServer {
    pub fn start(n: usize) -> Self {
        let (tx, rx) = mpsc::channel();
        let (addr, _server) = spawn_server("127.0.0.1:0", rx).expect("cloud server binds");
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let feeder = std::thread::spawn(move || {
            let mut k = 0u32;
            while !flag.load(Ordering::Relaxed) {
                let points = (0..n)
                    .map(|i| {
                        let a = i as f32 / n as f32 * std::f32::consts::TAU + k as f32 * 0.01;
                        [0.5 + 0.1 * a.cos(), 0.1 * a.sin(), 0.05]
                    })
                    .collect();
                let cloud = StreamCloud {
                    t_host_us: host_time::now_us(),
                    points,
                };
                if tx.send(cloud).is_err() {
                    return;
                }
                k += 1;
                std::thread::sleep(Duration::from_millis(33));
            }
        });
        Self {
            addr,
            stop,
            feeder: Some(feeder),
        }
    }
}

impl Drop for CloudServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(f) = self.feeder.take() {
            let _ = f.join();
        }
    }
}

/// A replay buffer with one episode of `steps` clouds of `n` points (and silent audio).
pub fn cloud_store(path: &Path, n: usize, steps: usize) {
    let mut w = ReplayBufferWriter::create(path, n).unwrap();
    let mut ep = Episode::new(n);
    for k in 0..steps {
        let cloud: Vec<f32> = (0..n)
            .flat_map(|i| [0.4 + 0.2 * i as f32 / n as f32, 0.01 * k as f32, 0.05])
            .collect();
        let state = [0.5, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0];
        ep.push(&Step {
            point_cloud: &cloud,
            state: &state,
            action: &state,
            audio_mel: &[40u8; 640],
            onset: &[0u8; 10],
            onset_strength: &[0.0f32; 10],
        })
        .unwrap();
    }
    let meta = EpisodeMeta {
        task: "t".into(),
        container: "c".into(),
        seed: 0,
        outcome: 0.0,
    };
    w.append_episode(&ep, &meta).unwrap();
    w.finish().unwrap();
}

/// A config file for the bench: serial audio on `pty`, clouds from `cloud` (a TOML fragment
/// for `[point_cloud]`), the NUC at `nuc`, plus `extra` TOML.
pub fn config(
    dir: &Path,
    policy: Option<&Path>,
    pty: &Path,
    cloud: &str,
    nuc: std::net::SocketAddr,
    extra: &str,
) -> PathBuf {
    let policy = policy.map_or(String::new(), |p| {
        format!(
            "[policy]\ncheckpoint = {:?}\nthreads = 1\n",
            p.display().to_string()
        )
    });
    let key = key_file(dir);
    let text = format!(
        "{policy}\n[audio]\nsource = \"serial\"\nport = {:?}\n\n[point_cloud]\n{cloud}\n\n[robot]\nnuc = \"{nuc}\"\nkey_file = {:?}\n\n{extra}\n",
        pty.display().to_string(),
        key.display().to_string()
    );
    let path = dir.join("robot.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// The `[point_cloud]` fragment for the simulator stream at `addr`.
pub fn sim_cloud(addr: std::net::SocketAddr) -> String {
    format!("source = \"sim\"\n[point_cloud.sim]\naddress = \"{addr}\"\n")
}
