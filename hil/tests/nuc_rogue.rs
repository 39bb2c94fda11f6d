//! A rogue sender against the emulated NUC, on UDP loopback, while a genuine authenticated
//! session runs: a sender with no key, with a wrong key, captured datagrams replayed, old
//! command numbers, a `Hello` hijack, a `Recover` from a stranger, and a flood of 100 000
//! datagrams. The arm follows only the genuine setpoints, the genuine session is never stopped,
//! each refusal lands in the counter of its reason, and the NUC's watchdog holds within its
//! period while the flood runs.
//!
//! The genuine host (the real `robot_link`) talks to the NUC through a relay that keeps a copy
//! of every host datagram: a sniffer on the path, so the rogue has real captures to replay. The
//! relay's socket is the session's address as the NUC sees it, so sending from it is a replay
//! with a forged source.

use avp_testkit::wait_until;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::sleep;
use std::time::{Duration, Instant};

use avp_emulators::nuc::{EmulatedNuc, FirstOrderRobot, NucConfig, NucStats};
use avp_host::motion::{MotionMode, Pose, Seconds, Setpoint, Twist};
use avp_host::robot_link::{Psk, RobotLink};
use avp_protocol::nuc_link::auth::{open, seal, Direction, MacKey};
use avp_protocol::nuc_link::{
    ErrorFlags, Hold, HostHello, HostToNuc, RobotMode, Setpoint as WireSetpoint, MAX_DATAGRAM,
    NUC_LINK_VERSION,
};
use nalgebra::{UnitQuaternion, Vector3};

const FLOOD: usize = 100_000;
/// The genuine path: x moves 2 cm and back every 2 s; y and z never change, so any rogue
/// influence on the arm's target shows in them.
const Y: f64 = 0.0;
const Z: f64 = 0.3;

fn key() -> Psk {
    Psk::from_bytes([0x5a; 32])
}

fn wrong_key() -> Psk {
    Psk::from_bytes([0x33; 32])
}

fn genuine_position(u: f64) -> Vector3<f64> {
    Vector3::new(0.5 + 0.01 * (1.0 - (std::f64::consts::PI * u).cos()), Y, Z)
}

fn tool_down() -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
}

fn setpoint(t: f64, position: Vector3<f64>) -> Setpoint {
    Setpoint {
        t: Seconds(t),
        pose: Pose::new(position, tool_down(), 0.0),
        velocity: Twist::default(),
        acceleration: Twist::default(),
        gripper_velocity: 0.0,
        gripper_acceleration: 0.0,
        mode: MotionMode::Tracking,
    }
}

/// The refusal counters, one per reason, by name.
fn refusals(s: &NucStats) -> [(&'static str, u64); 7] {
    [
        ("decode_errors", s.decode_errors),
        ("wrong_version", s.wrong_version),
        ("bad_mac", s.bad_mac),
        ("no_session", s.no_session),
        ("commands_stale", s.commands_stale),
        ("wrong_peer", s.wrong_peer),
        ("hello_replays", s.hello_replays),
    ]
}

/// The counters that rose from `a` to `b`, and by how much.
fn rose(a: &NucStats, b: &NucStats) -> Vec<(&'static str, u64)> {
    refusals(a)
        .iter()
        .zip(refusals(b))
        .filter(|(x, y)| y.1 != x.1)
        .map(|(x, y)| (x.0, y.1 - x.1))
        .collect()
}

/// Host ↔ NUC through a relay that keeps every host datagram.
struct Relay {
    addr: SocketAddr,
    /// The relay's own socket: the session's address as the NUC sees it.
    socket: UdpSocket,
    captured: Arc<Mutex<Vec<Vec<u8>>>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Relay {
    fn spawn(nuc: SocketAddr) -> Self {
        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        socket
            .set_read_timeout(Some(Duration::from_millis(5)))
            .unwrap();
        let addr = socket.local_addr().unwrap();
        let captured = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (socket, captured, stop) =
                (socket.try_clone().unwrap(), captured.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut host = None;
                let mut buf = [0u8; MAX_DATAGRAM + 1];
                while !stop.load(Ordering::SeqCst) {
                    let Ok((len, from)) = socket.recv_from(&mut buf) else {
                        continue;
                    };
                    if from == nuc {
                        if let Some(h) = host {
                            let _ = socket.send_to(&buf[..len], h);
                        }
                    } else {
                        host = Some(from);
                        let mut c = captured.lock().unwrap();
                        // Bounded: ~20 s of 1 kHz setpoints.
                        if c.len() < 20_000 {
                            c.push(buf[..len].to_vec());
                        }
                        drop(c);
                        let _ = socket.send_to(&buf[..len], nuc);
                    }
                }
            })
        };
        Self {
            addr,
            socket,
            captured,
            stop,
            thread: Some(thread),
        }
    }

    fn captured(&self) -> Vec<Vec<u8>> {
        self.captured.lock().unwrap().clone()
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn is_hello(datagram: &[u8]) -> bool {
    let mut d = datagram.to_vec();
    open(&mut d).is_ok_and(|o| o.is_hello())
}

fn sealed(msg: &HostToNuc, key: &MacKey) -> Vec<u8> {
    let mut out = [0u8; MAX_DATAGRAM];
    let n = seal(msg, Direction::HostToNuc, key, &mut out).unwrap();
    out[..n].to_vec()
}

/// A setpoint 1 mm off the genuine path in y and z: within the Panda's limits, so the NUC's
/// step check would let it through if it were authenticated.
fn rogue_setpoint(seq: u32) -> HostToNuc {
    HostToNuc::Setpoint(WireSetpoint {
        seq,
        t_host_us: avp_protocol::host_time::now_us(),
        position: [0.5, (Y + 0.001) as f32, (Z + 0.001) as f32],
        orientation: [1.0, 0.0, 0.0, 0.0],
        linear_velocity: [0.0; 3],
        angular_velocity: [0.0; 3],
        gripper: 0.0,
    })
}

fn hello(nonce: u8) -> HostToNuc {
    HostToNuc::Hello(HostHello {
        protocol_version: NUC_LINK_VERSION,
        t_host_us: 0,
        host_nonce: [nonce; 16],
    })
}

/// What a sender without the key can make: the unauthenticated v1 datagram, garbage, and a v2
/// frame with a made-up tag.
fn keyless() -> (Vec<u8>, Vec<Vec<u8>>, Vec<u8>) {
    let mut v1 = [0u8; MAX_DATAGRAM];
    let n = avp_protocol::encode(&rogue_setpoint(1_000_000), &mut v1).unwrap();
    let garbage = vec![
        Vec::new(),
        b"setpoint 0.5 0.0 0.3".to_vec(),
        vec![0u8; 40],
        vec![0xff; 300],
        (0..=255u8).collect(),
    ];
    let made_up = sealed(
        &rogue_setpoint(1_000_000),
        &Psk::from_bytes([1; 32]).session_key(&[0; 16], &[0; 16]),
    );
    (v1[..n].to_vec(), garbage, made_up)
}

/// The kernel's count of datagrams it dropped for the UDP socket bound to `addr` (its receive
/// buffer was full), from /proc/net/udp; `None` where that file is not there.
fn kernel_drops(addr: SocketAddr) -> Option<u64> {
    let text = std::fs::read_to_string("/proc/net/udp").ok()?;
    let port = format!(":{:04X}", addr.port());
    text.lines().skip(1).find_map(|l| {
        let f: Vec<&str> = l.split_whitespace().collect();
        (f.get(1)?.ends_with(&port)).then(|| f.last()?.parse().ok())?
    })
}

/// What the genuine host saw and did.
#[derive(Default)]
struct Genuine {
    /// Setpoints sent, the highest command number sent.
    sent: u64,
    max_seq: u32,
    /// The first command number after the latest resume: states acknowledging it or later
    /// must be Tracking.
    resumed_at: u32,
    /// States that should have been Tracking but were not (seq, mode, errors).
    not_tracking: Vec<(u32, RobotMode, ErrorFlags)>,
    /// States acknowledging a command number the genuine host never sent.
    foreign_seq: Vec<u32>,
    /// Arm targets off the genuine path (y, z).
    off_path: Vec<(f64, f64)>,
    /// The oldest state seen while streaming, ms.
    max_state_age_ms: f64,
    /// When the last setpoint was sent.
    last_sent: Option<Instant>,
    /// Seen: a watchdog hold while paused, at this instant.
    held_at: Option<Instant>,
    /// The command number the newest state acknowledges.
    acked: u32,
    /// At the end: sessions the link had to reopen, and whether its session is the first.
    reopened: u64,
    same_session: bool,
}

#[test]
fn a_rogue_sender_never_moves_the_arm_nor_stops_the_genuine_session() {
    let model = FirstOrderRobot::new(genuine_position(0.0), tool_down(), 0.0);
    let nuc = EmulatedNuc::spawn(NucConfig::new(key()), model).unwrap();
    let nuc_addr = nuc.local_addr();
    let relay = Relay::spawn(nuc_addr);
    let mut link = RobotLink::connect(relay.addr, &key()).unwrap();
    let hello_nonce = link.nuc_hello().nuc_nonce;
    // A genuine Recover, captured for the rogue: the last datagram on the path once it is.
    let n = relay.captured().len();
    link.send_recover().unwrap();
    assert!(wait_until(Duration::from_secs(2), || relay
        .captured()
        .len()
        > n));
    let genuine_recover = relay.captured()[n].clone();

    let paused = AtomicBool::new(false);
    let done = AtomicBool::new(false);
    let genuine = Mutex::new(Genuine::default());
    let flood_sent = AtomicUsize::new(0);
    let flood_held_at_sent = AtomicU64::new(u64::MAX);
    let rogue = UdpSocket::bind("127.0.0.1:0").unwrap();
    rogue.set_nonblocking(true).unwrap();

    std::thread::scope(|scope| {
        // The genuine host: setpoints along its path at ~1 kHz, each state checked, the arm's
        // target checked against the path.
        scope.spawn(|| {
            let start = Instant::now();
            let (mut u, mut last_t) = (0.0, 0.0);
            let mut next = start;
            let mut was_paused = false;
            while !done.load(Ordering::SeqCst) {
                let t = start.elapsed().as_secs_f64();
                let is_paused = paused.load(Ordering::SeqCst);
                let mut g = genuine.lock().unwrap();
                if !is_paused {
                    u += t - last_t;
                    let seq = link
                        .send_setpoint(&setpoint(t, genuine_position(u)))
                        .unwrap();
                    if was_paused || g.sent == 0 {
                        g.resumed_at = seq;
                    }
                    g.sent += 1;
                    g.max_seq = seq;
                    g.last_sent = Some(Instant::now());
                }
                was_paused = is_paused;
                last_t = t;
                if let Some(s) = link.latest() {
                    let st = s.state;
                    g.acked = st.last_command_seq;
                    if st.last_command_seq > g.max_seq {
                        g.foreign_seq.push(st.last_command_seq);
                    }
                    if !is_paused
                        && st.last_command_seq >= g.resumed_at
                        && (st.mode != RobotMode::Tracking || !st.errors.is_empty())
                    {
                        g.not_tracking
                            .push((st.last_command_seq, st.mode, st.errors));
                    }
                    if is_paused
                        && g.held_at.is_none()
                        && st.mode == RobotMode::Holding
                        && st.errors.contains(ErrorFlags::WATCHDOG)
                    {
                        g.held_at = Some(Instant::now());
                        flood_held_at_sent
                            .store(flood_sent.load(Ordering::SeqCst) as u64, Ordering::SeqCst);
                    }
                    if !is_paused {
                        let age = link.state_age(avp_protocol::host_time::now_us()).unwrap();
                        g.max_state_age_ms = g.max_state_age_ms.max(age.as_secs_f64() * 1e3);
                    }
                }
                let target = nuc.with_model(|m| m.target().position);
                if (target.y - Y).abs() > 1e-6 || (target.z - Z).abs() > 1e-6 {
                    g.off_path.push((target.y, target.z));
                }
                drop(g);
                next += Duration::from_millis(1);
                sleep(next.saturating_duration_since(Instant::now()));
            }
            let mut g = genuine.lock().unwrap();
            g.reopened = link.counters().sessions_reopened;
            g.same_session = link.current_hello().nuc_nonce == hello_nonce;
        });
        // A failed assertion below must still stop the streamer, or the scope never ends.
        struct Done<'a>(&'a AtomicBool);
        impl Drop for Done<'_> {
            fn drop(&mut self) {
                self.0.store(true, Ordering::SeqCst);
            }
        }
        let _done = Done(&done);
        let tracking = || nuc.mode() == RobotMode::Tracking;
        assert!(
            wait_until(Duration::from_secs(5), tracking),
            "the genuine session never tracked"
        );

        // Each phase: send, wait until the NUC has counted every datagram, compare the
        // counters that rose with the reasons expected, exactly.
        let send = |datagrams: &[Vec<u8>], from: &UdpSocket| {
            for d in datagrams {
                let _ = from.send_to(d, nuc_addr);
            }
        };
        let phase = |name: &str, expected: &[(&'static str, u64)], go: &dyn Fn()| {
            let before = nuc.stats();
            go();
            let n: u64 = expected.iter().map(|e| e.1).sum();
            let total = |s: &NucStats| refusals(s).iter().map(|r| r.1).sum::<u64>();
            assert!(
                wait_until(Duration::from_secs(5), || total(&nuc.stats())
                    >= total(&before) + n),
                "{name}: the NUC counted {:?} of {n}",
                rose(&before, &nuc.stats())
            );
            let after = nuc.stats();
            assert_eq!(rose(&before, &after), expected, "{name}");
            println!("{name}: {:?}", rose(&before, &after));
        };

        // 1. No key.
        let (v1, garbage, made_up) = keyless();
        phase(
            "no key",
            &[
                ("decode_errors", 50),
                ("wrong_version", 10),
                ("bad_mac", 10),
            ],
            &|| {
                for _ in 0..10 {
                    send(&garbage, &rogue);
                    send(&[v1.clone(), made_up.clone()], &rogue);
                }
            },
        );
        // 2. A wrong key: hellos and setpoints under it.
        let wrong = wrong_key();
        let wrong_hello = sealed(&hello(9), &wrong.hello_key());
        let wrong_setpoint = sealed(
            &rogue_setpoint(1_000_000),
            &wrong.session_key(&[9; 16], &hello_nonce),
        );
        phase("wrong key", &[("bad_mac", 20)], &|| {
            for _ in 0..10 {
                send(&[wrong_hello.clone(), wrong_setpoint.clone()], &rogue);
            }
        });
        // 3. Captured datagrams replayed from the rogue's address (once there are enough).
        assert!(wait_until(Duration::from_secs(5), || relay
            .captured()
            .len()
            > 200));
        let captured = relay.captured();
        let commands: Vec<Vec<u8>> = captured.iter().filter(|d| !is_hello(d)).cloned().collect();
        let recent = commands[commands.len() - 50..].to_vec();
        phase("replayed captures", &[("wrong_peer", 50)], &|| {
            send(&recent, &rogue)
        });
        // 4. Old numbers from the session's own address (a forged source).
        let oldest = commands[..50].to_vec();
        phase(
            "old numbers from the session's address",
            &[("commands_stale", 100)],
            &|| {
                send(&oldest, &relay.socket);
                send(&recent, &relay.socket);
            },
        );
        // 5. Hello hijack: the session's captured hello replayed, then its first command.
        let genuine_hello = captured.iter().find(|d| is_hello(d)).unwrap().clone();
        let answered = nuc.stats().hellos_answered;
        phase(
            "hello hijack",
            &[("wrong_peer", 1), ("hello_replays", 5)],
            &|| {
                for _ in 0..5 {
                    send(std::slice::from_ref(&genuine_hello), &rogue);
                }
                send(std::slice::from_ref(&commands[0]), &rogue);
            },
        );
        assert_eq!(nuc.stats().hellos_answered, answered);
        // 6. Recover from a stranger: forged under the hello key and a wrong key, the captured
        //    genuine one from the rogue and from the session's address.
        let forged_recovers = [
            sealed(
                &HostToNuc::Recover(Hold {
                    seq: 1_000_000,
                    t_host_us: 0,
                }),
                &key().hello_key(),
            ),
            sealed(
                &HostToNuc::Recover(Hold {
                    seq: 1_000_000,
                    t_host_us: 0,
                }),
                &wrong.session_key(&[9; 16], &hello_nonce),
            ),
        ];
        phase(
            "recover from a stranger",
            &[("bad_mac", 2), ("commands_stale", 1), ("wrong_peer", 1)],
            &|| {
                send(&forged_recovers, &rogue);
                send(std::slice::from_ref(&genuine_recover), &rogue);
                send(std::slice::from_ref(&genuine_recover), &relay.socket);
            },
        );
        assert!(tracking(), "the genuine session stopped tracking");

        // 7. The flood: the genuine host pauses, 100 000 datagrams of every kind above come
        //    as fast as the rogue can send, and the watchdog must hold on time meanwhile.
        let kinds: Vec<Vec<u8>> = garbage
            .iter()
            .cloned()
            .chain([
                v1.clone(),
                made_up.clone(),
                wrong_hello.clone(),
                wrong_setpoint.clone(),
                recent[0].clone(),
                genuine_hello.clone(),
                forged_recovers[0].clone(),
            ])
            .collect();
        // Counted from the pause: the watchdog (50 ms) may hold while the wait below makes sure
        // the link has been quiet for 50 ms.
        let holds_at_pause = nuc.stats().watchdog_holds;
        paused.store(true, Ordering::SeqCst);
        // The streamer sends under the lock: once it is free, no setpoint follows.
        drop(genuine.lock().unwrap());
        // A setpoint sent just before the pause may still be in the relay: wait until the NUC
        // has read nothing new for 50 ms, so every datagram counted below is the rogue's.
        let mut last = (nuc.stats().datagrams, Instant::now());
        assert!(
            wait_until(Duration::from_secs(5), || {
                let now = nuc.stats().datagrams;
                if now != last.0 {
                    last = (now, Instant::now());
                }
                last.1.elapsed() >= Duration::from_millis(50)
            }),
            "the genuine link never went quiet"
        );
        let before = nuc.stats();
        let drops_before = kernel_drops(nuc_addr);
        let (rogue, flood_sent) = (&rogue, &flood_sent);
        let flood = scope.spawn(move || {
            let start = Instant::now();
            for i in 0..FLOOD {
                let _ = rogue.send_to(&kinds[i % kinds.len()], nuc_addr);
                flood_sent.store(i + 1, Ordering::SeqCst);
            }
            start.elapsed()
        });
        assert!(
            wait_until(Duration::from_secs(10), || genuine
                .lock()
                .unwrap()
                .held_at
                .is_some()),
            "the NUC never held during the flood"
        );
        let flood_took = flood.join().unwrap();
        let held_at_sent = flood_held_at_sent.load(Ordering::SeqCst);
        // Every flood datagram is either read by the NUC or dropped by the kernel (its
        // receive buffer full): wait until they add up.
        let drained = |s: &NucStats| s.datagrams - before.datagrams;
        let settled = match (drops_before, kernel_drops(nuc_addr)) {
            (Some(d0), Some(_)) => wait_until(Duration::from_secs(10), || {
                drained(&nuc.stats()) + kernel_drops(nuc_addr).unwrap_or(0) - d0 >= FLOOD as u64
            }),
            _ => {
                let mut last = u64::MAX;
                wait_until(Duration::from_secs(10), || {
                    let d = nuc.stats().datagrams;
                    let quiet = d == last;
                    last = d;
                    sleep(Duration::from_millis(20));
                    quiet
                })
            }
        };
        assert!(settled, "the flood never drained");
        let after = nuc.stats();
        let read = drained(&after);
        let dropped = kernel_drops(nuc_addr).zip(drops_before).map(|(a, b)| a - b);
        let counted = rose(&before, &after);
        println!(
            "flood: {FLOOD} datagrams in {flood_took:?} ({:.0}/s); the NUC read {read}, the \
             kernel dropped {dropped:?}; {} ticks at the drain limit; refusals {counted:?}",
            FLOOD as f64 / flood_took.as_secs_f64(),
            after.ticks_at_drain_limit - before.ticks_at_drain_limit,
        );
        // Every datagram read was refused, under its reason; nothing reached the arm.
        assert_eq!(
            counted.iter().map(|c| c.1).sum::<u64>(),
            read,
            "{counted:?}"
        );
        for reason in [
            "decode_errors",
            "wrong_version",
            "bad_mac",
            "wrong_peer",
            "hello_replays",
        ] {
            assert!(
                counted.iter().any(|c| c.0 == reason),
                "{reason} not counted: {counted:?}"
            );
        }
        if let Some(d) = dropped {
            assert_eq!(read + d, FLOOD as u64, "read {read} + dropped {d}");
        }
        assert_eq!(after.setpoints_applied, before.setpoints_applied);
        assert!(after.ticks_at_drain_limit > before.ticks_at_drain_limit);
        // The watchdog held within its period, by the NUC's clock and by the host's.
        assert_eq!(after.watchdog_holds, holds_at_pause + 1);
        let nuc_ms = after.watchdog_hold_after_us as f64 / 1e3;
        let g = genuine.lock().unwrap();
        let host_ms = (g.held_at.unwrap() - g.last_sent.unwrap()).as_secs_f64() * 1e3;
        drop(g);
        println!(
            "watchdog: held {nuc_ms:.1} ms after the last setpoint by the NUC's clock, seen by \
             the host {host_ms:.1} ms after sending it, with {held_at_sent} of {FLOOD} flood \
             datagrams sent"
        );
        assert!(
            held_at_sent < FLOOD as u64,
            "the flood was over before the hold"
        );
        // Generous upper bounds: a loaded 2-core machine; the rule itself is core.rs's test.
        assert!(
            (50.0..150.0).contains(&nuc_ms),
            "NUC held after {nuc_ms} ms"
        );
        assert!(
            (50.0..250.0).contains(&host_ms),
            "host saw the hold after {host_ms} ms"
        );

        // The session goes on: the genuine host resumes where it paused and tracks again.
        paused.store(false, Ordering::SeqCst);
        assert!(
            wait_until(Duration::from_secs(5), || {
                let g = genuine.lock().unwrap();
                g.acked >= g.resumed_at && tracking()
            }),
            "the genuine session did not resume after the flood"
        );
        let seen = genuine.lock().unwrap().sent;
        assert!(wait_until(Duration::from_secs(5), || genuine
            .lock()
            .unwrap()
            .sent
            > seen + 100));
        done.store(true, Ordering::SeqCst);
    });

    let st = nuc.stats();
    let g = genuine.into_inner().unwrap();
    println!(
        "genuine: {} setpoints sent, {} applied; oldest state while streaming {:.1} ms; NUC \
         totals: {:?}; sessions opened {}, setpoints refused {}",
        g.sent,
        st.setpoints_applied,
        g.max_state_age_ms,
        refusals(&st),
        st.sessions_opened,
        st.setpoints_rejected
    );
    assert!(
        g.off_path.is_empty(),
        "the arm left the genuine path: {:?}",
        &g.off_path[..g.off_path.len().min(5)]
    );
    assert!(
        g.foreign_seq.is_empty(),
        "foreign commands applied: {:?}",
        g.foreign_seq
    );
    assert!(
        g.not_tracking.is_empty(),
        "the genuine session was disturbed: {:?}",
        g.not_tracking
    );
    assert_eq!(st.sessions_opened, 1, "{st:?}");
    assert_eq!(st.setpoints_rejected, 0, "{st:?}");
    assert!(st.setpoints_applied <= g.sent, "{st:?}");
    assert_eq!(st.no_session, 0);
    // The genuine link never needed a new session; the rogue never got an answer.
    assert_eq!((g.reopened, g.same_session), (0, true));
    let mut buf = [0u8; MAX_DATAGRAM];
    assert!(
        rogue.recv_from(&mut buf).is_err(),
        "the NUC answered the rogue"
    );
}
