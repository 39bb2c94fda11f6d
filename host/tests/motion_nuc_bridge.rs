//! The host's `robot_link` against the real Python NUC bridge (`nuc/avp_nuc_bridge.py --fake`:
//! the same program as on the NUC, with a simulated arm instead of panda-py): hello, states,
//! setpoint tracking and the bridge's 50 ms watchdog, over UDP on loopback, also while a rogue
//! floods it with 100 000 datagrams. Every check waits for the state it expects under a
//! deadline. Skipped without `python3` (a failure under `AVP_REQUIRE_TOOLS`, as in CI).

use avp_testkit::wait_until;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::thread::sleep;
use std::time::{Duration, Instant};

use avp_host::motion::{Pose, Seconds, Setpoint, Twist};
use avp_host::robot_link::RobotLink;
use avp_protocol::nuc_link::{ErrorFlags, RobotMode};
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
    avp_testkit::python3("the Python bridge test")?;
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
            0.0,
        ),
        velocity: Twist::default(),
        acceleration: Twist::default(),
        gripper_velocity: 0.0,
        gripper_acceleration: 0.0,
        mode: avp_host::motion::MotionMode::Tracking,
    }
}

/// Setpoints every 2 ms for `secs`, creeping from x = 0.45 + 0.005·t0/0.3 at 5 mm per 0.3 s
/// to rest at x = 0.455; on until at least 60 were sent and a state acknowledging one of them
/// said `Tracking` (a slow Python on a loaded machine: at most 10 s). When the last was sent,
/// and whether that state came.
fn creep(link: &mut RobotLink, t0: f64, secs: f64) -> (Instant, bool) {
    let start = Instant::now();
    let (mut last, mut first, mut tracked, mut sent) = (start, None, false, 0);
    while (start.elapsed().as_secs_f64() < secs || !tracked || sent < 60)
        && start.elapsed() < Duration::from_secs(10)
    {
        let t = t0 + start.elapsed().as_secs_f64();
        let seq = link
            .send_setpoint(&setpoint(t, 0.45 + 0.005 * (t / 0.3).min(1.0)))
            .unwrap();
        sent += 1;
        let first = *first.get_or_insert(seq);
        last = Instant::now();
        tracked |= link.latest().is_some_and(|s| {
            s.state.last_command_seq >= first && s.state.mode == RobotMode::Tracking
        });
        sleep(Duration::from_millis(2));
    }
    (last, tracked)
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
        RobotMode::Holding
    );

    // 0.3 s of setpoints creeping 5 mm in x (Python may not keep a strict 1 kHz; 2 ms here).
    let (last, tracked) = creep(&mut link, 0.0, 0.3);
    assert!(tracked, "no state said Tracking while streaming");
    assert!(
        wait_until(Duration::from_secs(2), || link.latest().is_some_and(|s| s
            .pose()
            .is_some_and(|p| (p.position.x - 0.455).abs() < 2e-3))),
        "fake arm at {:?}",
        link.latest().and_then(|s| s.pose())
    );
    assert!(link.latest().unwrap().state.last_command_seq > 50);

    // Silence: the bridge's own watchdog holds after 50 ms.
    assert!(
        wait_until(Duration::from_secs(2), || link
            .latest()
            .is_some_and(|s| s.state.mode == RobotMode::Holding)),
        "the bridge never held"
    );
    let held = last.elapsed();
    assert!(link
        .latest()
        .unwrap()
        .state
        .errors
        .contains(ErrorFlags::WATCHDOG));
    assert!(held >= Duration::from_millis(50), "held after {held:?}");
    let c = link.counters();
    println!("python bridge: hold after {held:?}; link counters {c:?}");
    assert!(c.states_received > 100 && c.decode_errors == 0, "{c:?}");
    assert_eq!(c.bad_mac, 0, "{c:?}");
}

#[test]
fn the_python_bridge_refuses_a_group_readable_key_file_with_exit_2() {
    use std::os::unix::fs::PermissionsExt;
    if avp_testkit::python3("the Python bridge's key-file check").is_none() {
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

#[test]
fn the_python_bridge_holds_on_its_watchdog_under_a_flood() {
    use avp_protocol::nuc_link::auth::{seal, Direction};
    use avp_protocol::nuc_link::{HostHello, HostToNuc, MAX_DATAGRAM, NUC_LINK_VERSION};
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

    const FLOOD: usize = 10_000_000;
    let dir = tempfile::tempdir().unwrap();
    let Some((_bridge, port)) = start_bridge(dir.path()) else {
        return;
    };
    let mut link = RobotLink::connect(("127.0.0.1", port), &key()).unwrap();
    let (last, tracked) = creep(&mut link, 0.0, 0.2);
    assert!(tracked, "no state said Tracking while streaming");
    let refused_before = link.latest().unwrap().state.refused_datagrams;

    // What a rogue without the key can send: garbage, the old unauthenticated format, and
    // hellos and commands under a wrong key.
    let wrong = avp_host::robot_link::Psk::from_bytes([0x33; 32]);
    let sealed = |msg: &HostToNuc, key: &avp_protocol::nuc_link::auth::MacKey| {
        let mut out = [0u8; MAX_DATAGRAM];
        let n = seal(msg, Direction::HostToNuc, key, &mut out).unwrap();
        out[..n].to_vec()
    };
    let hold = HostToNuc::Hold(avp_protocol::nuc_link::Hold {
        seq: 1_000_000,
        t_host_us: 0,
    });
    let mut v1 = [0u8; MAX_DATAGRAM];
    let n = avp_protocol::encode(&hold, &mut v1).unwrap();
    let kinds = [
        b"not a frame".to_vec(),
        v1[..n].to_vec(),
        sealed(
            &HostToNuc::Hello(HostHello {
                protocol_version: NUC_LINK_VERSION,
                t_host_us: 0,
                host_nonce: [9; 16],
            }),
            &wrong.hello_key(),
        ),
        sealed(&hold, &wrong.session_key(&[9; 16], &[9; 16])),
    ];
    let rogue = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let bridge_addr = std::net::SocketAddr::from(([127, 0, 0, 1], port));
    let sent = AtomicUsize::new(0);
    let seen_holding = AtomicBool::new(false);
    // The genuine host fell silent at `last`; the flood starts now and goes on until the hold
    // is seen (however slow the machine, at most FLOOD datagrams): the watchdog must hold
    // meanwhile.
    let (held, sent_at_hold, flood_took) = std::thread::scope(|scope| {
        let flood = scope.spawn(|| {
            let start = Instant::now();
            for i in 0..FLOOD {
                if seen_holding.load(Ordering::SeqCst) {
                    break;
                }
                let _ = rogue.send_to(&kinds[i % kinds.len()], bridge_addr);
                sent.store(i + 1, Ordering::SeqCst);
            }
            start.elapsed()
        });
        let holding = wait_until(Duration::from_secs(5), || {
            link.latest().is_some_and(|s| {
                s.state.mode == RobotMode::Holding && s.state.errors.contains(ErrorFlags::WATCHDOG)
            })
        });
        let (held, at) = (last.elapsed(), sent.load(Ordering::SeqCst));
        seen_holding.store(true, Ordering::SeqCst);
        assert!(holding, "the bridge never held during the flood");
        (held, at, flood.join().unwrap())
    });
    // The refusals reach the host in the states (their sum, `refused_datagrams`).
    assert!(wait_until(Duration::from_secs(5), || link
        .latest()
        .is_some_and(|s| s.state.refused_datagrams > refused_before)));
    let refused = link.latest().unwrap().state.refused_datagrams - refused_before;
    let c = link.counters();
    println!(
        "python bridge flood: {} datagrams in {flood_took:?}; watchdog held {held:?} after \
         the last setpoint, {sent_at_hold} flood datagrams sent by then; {refused} refused by \
         the bridge so far (the kernel drops what its 16 per tick leave); link counters {c:?}",
        sent.load(Ordering::SeqCst)
    );
    assert!(sent_at_hold < FLOOD, "the flood was over before the hold");
    assert!(held >= Duration::from_millis(50), "held after {held:?}");
    // Generous: Python on a loaded 2-core machine.
    assert!(held < Duration::from_secs(1), "held after {held:?}");
    // The session goes on: a setpoint at the held pose resumes tracking.
    let (_, tracked) = creep(&mut link, 0.2, 0.1);
    assert!(tracked, "the session did not resume after the flood");
    assert_eq!((c.sessions_reopened, c.bad_mac), (0, 0), "{c:?}");
}
