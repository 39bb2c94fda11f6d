//! The host's `robot_link` against the real Python NUC bridge (`nuc/avp_nuc_bridge.py --fake`:
//! the same program as on the NUC, with a simulated arm instead of panda-py): hello, states,
//! setpoint tracking and the bridge's 50 ms watchdog, over UDP on loopback.
//! Prints SKIPPED when `python3` is not on PATH.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::thread::sleep;
use std::time::{Duration, Instant};

use avp_host::motion::{Pose, Seconds, Setpoint, Twist};
use avp_host::robot_link::RobotLink;
use avp_protocol::nuc_link::{ControllerMode, ErrorFlags};
use nalgebra::{UnitQuaternion, Vector3};

/// Kills the bridge when the test ends, however it ends.
struct Bridge(Child);

impl Drop for Bridge {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The key both sides use (written to a 0600 file for the bridge).
fn key() -> avp_host::robot_link::Psk {
    avp_host::robot_link::Psk::from_bytes([0x42; 32])
}

fn start_bridge(dir: &Path) -> Option<(Bridge, u16)> {
    if Command::new("python3").arg("--version").output().is_err() {
        println!("SKIPPED: python3 not on PATH; the Python bridge test did not run");
        return None;
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../nuc/avp_nuc_bridge.py");
    let key_file = {
        use std::os::unix::fs::PermissionsExt;
        let path = dir.join("nuc.key");
        std::fs::write(&path, "42".repeat(32)).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        path
    };
    let mut child = Command::new("python3")
        .arg(&script)
        .args([
            "--fake",
            "--bind",
            "127.0.0.1",
            "--port",
            "0",
            "--max-runtime",
            "30",
        ])
        .arg("--key-file")
        .arg(&key_file)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("python3 starts");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let port = line
        .trim()
        .rsplit(':')
        .next()
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("bridge said {line:?}"));
    Some((Bridge(child), port))
}

fn setpoint(t: f64, x: f64) -> Setpoint {
    Setpoint {
        t: Seconds(t),
        // The fake arm starts at (0.45, 0, 0.30), tool down.
        pose: Pose::new(
            Vector3::new(x, 0.0, 0.30),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        ),
        velocity: Twist::default(),
        acceleration: Twist::default(),
        gripper: 0.0,
        gripper_velocity: 0.0,
        gripper_acceleration: 0.0,
        mode: avp_host::motion::MotionMode::Tracking,
    }
}

#[test]
fn robot_link_talks_to_the_python_bridge() {
    let dir = tempfile::tempdir().unwrap();
    let Some((_bridge, port)) = start_bridge(dir.path()) else {
        return;
    };
    let mut link = RobotLink::connect(("127.0.0.1", port), &key()).unwrap();
    assert_eq!(link.nuc_hello().bridge.as_str(), "panda-py-fake");
    assert_eq!(
        link.wait_for_state(None, Duration::from_secs(2))
            .unwrap()
            .state
            .mode,
        ControllerMode::Holding
    );

    // 0.3 s of setpoints creeping 5 mm in x (Python may not keep a strict 1 kHz; 2 ms here).
    let start = Instant::now();
    let mut last = start;
    while start.elapsed() < Duration::from_millis(300) {
        let t = start.elapsed().as_secs_f64();
        link.send_setpoint(&setpoint(t, 0.45 + 0.005 * (t / 0.3)))
            .unwrap();
        last = Instant::now();
        sleep(Duration::from_millis(2));
    }
    let s = link
        .wait_for_state(None, Duration::from_millis(50))
        .unwrap();
    assert_eq!(s.state.mode, ControllerMode::Tracking);
    let (pose, _) = s.pose().unwrap();
    assert!(
        (pose.position.x - 0.455).abs() < 2e-3,
        "fake arm at {:?}",
        pose.position
    );
    assert!(s.state.last_command_seq > 50);

    // Silence: the bridge's own watchdog holds after 50 ms.
    let held = loop {
        let s = link.latest().unwrap();
        if s.state.mode == ControllerMode::Holding {
            assert!(s.state.errors.contains(ErrorFlags::WATCHDOG));
            break last.elapsed();
        }
        assert!(
            last.elapsed() < Duration::from_secs(1),
            "the bridge never held"
        );
        sleep(Duration::from_micros(500));
    };
    assert!(held >= Duration::from_millis(50), "held after {held:?}");
    let c = link.counters();
    println!("python bridge: hold after {held:?}; link counters {c:?}");
    assert!(c.states_received > 100 && c.decode_errors == 0, "{c:?}");
    assert_eq!(c.bad_mac, 0, "{c:?}");
}

#[test]
fn the_python_bridge_refuses_a_group_readable_key_file_with_exit_2() {
    use std::os::unix::fs::PermissionsExt;
    if Command::new("python3").arg("--version").output().is_err() {
        println!("SKIPPED: python3 not on PATH");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nuc.key");
    std::fs::write(&path, "42".repeat(32)).unwrap();
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o640)).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../nuc/avp_nuc_bridge.py");
    let out = Command::new("python3")
        .arg(&script)
        .args(["--fake", "--bind", "127.0.0.1", "--port", "0", "--key-file"])
        .arg(&path)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("chmod 600"), "{err}");
    // No --bind: argparse refuses, also with 2.
    let out = Command::new("python3")
        .arg(&script)
        .args(["--fake", "--key-file"])
        .arg(&path)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
}
