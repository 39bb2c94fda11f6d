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

fn start_bridge() -> Option<(Bridge, u16)> {
    if Command::new("python3").arg("--version").output().is_err() {
        println!("SKIPPED: python3 not on PATH; the Python bridge test did not run");
        return None;
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../nuc/avp_nuc_bridge.py");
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
    let Some((_bridge, port)) = start_bridge() else {
        return;
    };
    let mut link = RobotLink::connect(("127.0.0.1", port)).unwrap();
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
}
