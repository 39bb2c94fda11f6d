//! UDP round trip: the host's `robot_link` against the emulated NUC, with the smoother in the
//! loop; loss and reordering counters; the NUC's 50 ms watchdog; the resume rule; a rogue
//! sender on loopback (no key, wrong key, replays, old numbers, hello hijack, recover, a flood)
//! that never moves the arm nor stops the genuine session.

use std::net::UdpSocket;
use std::thread::sleep;
use std::time::{Duration, Instant};

use avp_hil::nuc::{EmulatedNuc, FirstOrderRobot, LinkFaults, NucConfig, NucStats, RobotModel};
use avp_host::motion::{to_action, Pose, Seconds, Smoother, SmootherConfig, TimedActions};
use avp_host::robot_link::{Psk, RobotLink};
use avp_protocol::nuc_link::auth::{open, seal, Direction};
use avp_protocol::nuc_link::{
    ControllerMode, ErrorFlags, Hold, HostHello, HostToNuc, Refusal, Setpoint, MAX_DATAGRAM,
    NUC_LINK_VERSION,
};
use nalgebra::{UnitQuaternion, Vector3};

fn key() -> Psk {
    Psk::from_bytes([0x5a; 32])
}

/// Waits up to `timeout` for `f` to hold; whether it did.
fn wait_until(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    loop {
        if f() {
            return true;
        }
        if Instant::now() >= deadline {
            return false;
        }
        sleep(Duration::from_micros(200));
    }
}

fn home() -> Pose {
    Pose::new(
        Vector3::new(0.5, 0.0, 0.3),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
    )
}

fn nuc(faults: LinkFaults) -> EmulatedNuc<FirstOrderRobot> {
    let h = home();
    let model = FirstOrderRobot::new(h.position, h.orientation, 0.0);
    EmulatedNuc::spawn(
        NucConfig {
            faults,
            ..NucConfig::new(key())
        },
        model,
    )
    .unwrap()
}

/// Streams smoother setpoints at ~1 kHz for `secs`, towards `goal`; returns the smoother and
/// when the last setpoint was sent.
fn stream(link: &mut RobotLink, goal: Vector3<f64>, secs: f64) -> (Smoother, Instant) {
    let start = Instant::now();
    let t0 = Seconds(0.0);
    let mut s = Smoother::new(SmootherConfig::default(), t0, home(), 0.0).unwrap();
    let a = to_action(&Pose::new(goal, home().orientation), 0.5);
    s.set_chunk(&TimedActions::uniform(Seconds(0.1), Seconds(0.1), &[a]))
        .unwrap();
    let mut next = start;
    let mut sent = start;
    while start.elapsed().as_secs_f64() < secs {
        let sp = s.step(Seconds(start.elapsed().as_secs_f64()));
        link.send_setpoint(&sp).unwrap();
        sent = Instant::now();
        next += Duration::from_millis(1);
        sleep(next.saturating_duration_since(Instant::now()));
    }
    (s, sent)
}

#[test]
fn setpoints_move_the_emulated_robot_and_states_come_back() {
    let nuc = nuc(LinkFaults::default());
    let mut link = RobotLink::connect(nuc.local_addr(), &key()).unwrap();
    assert_eq!(link.nuc_hello().bridge.as_str(), "hil-emulated");
    assert_eq!(link.nuc_hello().state_rate_hz, 1000);
    let first = link
        .wait_for_state(None, Duration::from_secs(1))
        .expect("states stream");
    assert_eq!(first.state.mode, ControllerMode::Holding);
    let goal = Vector3::new(0.52, 0.01, 0.3);
    stream(&mut link, goal, 0.6);
    let last = link
        .wait_for_state(None, Duration::from_millis(100))
        .unwrap();
    let (pose, closure) = last.pose().unwrap();
    assert!(
        (pose.position - goal).norm() < 2e-3,
        "robot at {:?}",
        pose.position
    );
    assert!((closure - 0.5).abs() < 0.05, "closure {closure}");
    assert_eq!(last.state.mode, ControllerMode::Tracking);
    assert!(last.state.last_command_seq > 300);
    let c = link.counters();
    println!("link counters: {c:?}; nuc: {:?}", nuc.stats());
    assert!(c.states_received > 300, "{c:?}");
    assert_eq!(c.decode_errors, 0);
    assert!(nuc.stats().setpoints_applied > 300);
    // Age for the watchdog: fresh while streaming.
    let age = link.state_age(avp_host::host_time::now_us()).unwrap();
    assert!(age < Duration::from_millis(50), "{age:?}");
}

#[test]
fn lost_and_reordered_states_are_counted_and_never_go_backwards() {
    let nuc = nuc(LinkFaults {
        drop_every: 10,
        swap_every: 7,
        pause: false,
    });
    let link = RobotLink::connect(nuc.local_addr(), &key()).unwrap();
    let mut last_seq = 0;
    let start = Instant::now();
    while start.elapsed() < Duration::from_millis(400) {
        if let Some(s) = link.latest() {
            assert!(
                s.state.seq >= last_seq,
                "latest went back from {last_seq} to {}",
                s.state.seq
            );
            last_seq = s.state.seq;
        }
        sleep(Duration::from_micros(300));
    }
    // Stop the faults and let the last held-back state drain.
    nuc.set_faults(LinkFaults::default());
    let seen = link.counters().states_received;
    assert!(wait_until(Duration::from_secs(2), || link
        .counters()
        .states_received
        > seen + 10));
    let (c, n) = (link.counters(), nuc.stats());
    println!("link counters: {c:?}; nuc: {n:?}");
    assert!(n.states_dropped > 20 && n.states_reordered > 20, "{n:?}");
    // A reordered state is first missing (a gap), then late.
    assert!(
        c.states_late.abs_diff(n.states_reordered) <= 1,
        "{c:?} vs {n:?}"
    );
    let expected_lost = n.states_dropped + n.states_reordered;
    assert!(c.states_lost.abs_diff(expected_lost) <= 2, "{c:?} vs {n:?}");
}

#[test]
fn nuc_watchdog_holds_50_ms_after_the_last_setpoint_and_refuses_far_resumes() {
    let nuc = nuc(LinkFaults::default());
    let mut link = RobotLink::connect(nuc.local_addr(), &key()).unwrap();
    let (s, stopped) = stream(&mut link, Vector3::new(0.51, 0.0, 0.3), 0.15);
    assert_eq!(
        link.wait_for_state(None, Duration::from_millis(10))
            .unwrap()
            .state
            .mode,
        ControllerMode::Tracking
    );
    let held = loop {
        let s = link.latest().unwrap();
        if s.state.mode == ControllerMode::Holding {
            break stopped.elapsed();
        }
        assert!(
            stopped.elapsed() < Duration::from_millis(500),
            "the NUC never held"
        );
        sleep(Duration::from_micros(200));
    };
    assert!(
        held >= Duration::from_millis(50),
        "held after {held:?}: too early"
    );
    // Scheduling on a loaded machine adds latency; the rule itself is tested in core.rs.
    assert!(held < Duration::from_millis(200), "held after {held:?}");
    assert!(link
        .latest()
        .unwrap()
        .state
        .errors
        .contains(ErrorFlags::WATCHDOG));
    assert_eq!(nuc.stats().watchdog_holds, 1);

    // A setpoint 5 cm away is refused; one at the held pose resumes.
    let mut far = *s.last_setpoint();
    far.pose.position.x += 0.05;
    let seq = link.send_setpoint(&far).unwrap();
    // Wait for the state that reports the refusal (the NUC echoes the command's number).
    assert!(
        wait_until(Duration::from_secs(2), || link
            .latest()
            .is_some_and(|s| s.state.last_command_seq >= seq)),
        "no state after the far setpoint"
    );
    let st = link.latest().unwrap().state;
    assert_eq!(st.mode, ControllerMode::Holding);
    assert!(st.errors.contains(ErrorFlags::SETPOINT_REJECTED));
    assert_eq!(st.refusal, Refusal::ResumeTooFar);
    link.send_setpoint(s.last_setpoint()).unwrap();
    assert!(
        wait_until(Duration::from_secs(2), || link
            .latest()
            .is_some_and(|s| s.state.mode == ControllerMode::Tracking)),
        "the near setpoint did not resume tracking"
    );
}

#[test]
fn paused_states_make_the_link_stale() {
    let nuc = nuc(LinkFaults::default());
    let link = RobotLink::connect(nuc.local_addr(), &key()).unwrap();
    link.wait_for_state(None, Duration::from_secs(1)).unwrap();
    nuc.set_faults(LinkFaults {
        pause: true,
        ..LinkFaults::default()
    });
    let age = || link.state_age(avp_host::host_time::now_us()).unwrap();
    assert!(
        wait_until(Duration::from_secs(2), || age()
            > Duration::from_millis(100)),
        "{:?}",
        age()
    );
    nuc.set_faults(LinkFaults::default());
    assert!(
        wait_until(Duration::from_secs(2), || age() < Duration::from_millis(20)),
        "{:?}",
        age()
    );
}

#[test]
fn connect_fails_clearly_without_a_nuc() {
    let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = socket.local_addr().unwrap();
    drop(socket);
    let err = RobotLink::connect_timeout(addr, &key(), Duration::from_millis(300))
        .err()
        .expect("no NUC");
    assert!(
        err.to_string().contains("no answer from the NUC bridge"),
        "{err}"
    );
}

/// A rogue sender on loopback, from its own socket.
struct Rogue {
    socket: UdpSocket,
    to: std::net::SocketAddr,
}

impl Rogue {
    fn new(to: std::net::SocketAddr) -> Self {
        Self {
            socket: UdpSocket::bind("127.0.0.1:0").unwrap(),
            to,
        }
    }

    fn send(&self, datagram: &[u8]) {
        let _ = self.socket.send_to(datagram, self.to);
    }
}

fn sealed(msg: &HostToNuc, key: &avp_protocol::nuc_link::auth::MacKey) -> Vec<u8> {
    let mut out = [0u8; MAX_DATAGRAM];
    let n = seal(msg, Direction::HostToNuc, key, &mut out).unwrap();
    out[..n].to_vec()
}

fn far_setpoint(seq: u32) -> HostToNuc {
    HostToNuc::Setpoint(Setpoint {
        seq,
        t_host_us: u64::from(seq),
        position: [0.3, 0.2, 0.5],
        orientation: [1.0, 0.0, 0.0, 0.0],
        linear_velocity: [0.0; 3],
        angular_velocity: [0.0; 3],
        gripper: 1.0,
    })
}

/// Waits until the NUC has counted `n` more datagrams than `before` (they are all read).
fn wait_read(nuc: &EmulatedNuc<FirstOrderRobot>, before: &NucStats, n: u64) {
    assert!(
        wait_until(Duration::from_secs(5), || nuc.stats().datagrams
            >= before.datagrams + n),
        "the NUC read {} of {n} datagrams",
        nuc.stats().datagrams - before.datagrams
    );
}

#[test]
fn a_rogue_sender_never_moves_the_arm_nor_stops_the_session() {
    let nuc = nuc(LinkFaults::default());
    let addr = nuc.local_addr();
    let mut link = RobotLink::connect(addr, &key()).unwrap();
    let rogue = Rogue::new(addr);
    let at = |nuc: &EmulatedNuc<FirstOrderRobot>| nuc.with_model(|m| m.state().position);
    let home = at(&nuc);
    let moved = |nuc: &EmulatedNuc<FirstOrderRobot>| (at(nuc) - home).norm();

    // The genuine session streams setpoints at the home pose.
    stream(&mut link, home, 0.05);
    let genuine_seq = link.latest().unwrap().state.last_command_seq;
    assert!(genuine_seq > 10);
    let before = nuc.stats();
    let wrong = Psk::from_bytes([0x33; 32]);
    // 1. No key: the unauthenticated v1 datagram, and a v2 one with a zero tag.
    let mut v1 = [0u8; MAX_DATAGRAM];
    let n = avp_protocol::encode(&far_setpoint(genuine_seq + 100), &mut v1).unwrap();
    rogue.send(&v1[..n]);
    // A v2 datagram whose tag is garbage (what a sender without the key can make).
    let zero_tag = sealed(
        &far_setpoint(genuine_seq + 100),
        &Psk::from_bytes([1; 32]).session_key(&[0; 16], &[0; 16]),
    );
    rogue.send(&zero_tag);
    // 2. Wrong key: a hello and a setpoint.
    let forged_hello = HostToNuc::Hello(HostHello {
        protocol_version: NUC_LINK_VERSION,
        t_host_us: 0,
        host_nonce: [9; 16],
    });
    rogue.send(&sealed(&forged_hello, &wrong.hello_key()));
    rogue.send(&sealed(
        &far_setpoint(genuine_seq + 101),
        &wrong.session_key(&[1; 16], &[2; 16]),
    ));
    // 3. Recover without the session key (hello key and a guessed session key).
    let recover = HostToNuc::Recover(Hold {
        seq: genuine_seq + 102,
        t_host_us: 0,
    });
    rogue.send(&sealed(&recover, &key().hello_key()));
    rogue.send(&sealed(&recover, &key().session_key(&[0; 16], &[0; 16])));
    wait_read(&nuc, &before, 6);
    let st = nuc.stats();
    assert_eq!(st.wrong_version - before.wrong_version, 1, "{st:?}");
    assert_eq!(st.bad_mac - before.bad_mac, 5, "{st:?}");

    // 4. Hello hijack: a genuine hello (the right key), replayed from the rogue's address, and
    //    its follow-up commands under a key the rogue cannot derive.
    let hijack = HostToNuc::Hello(HostHello {
        protocol_version: NUC_LINK_VERSION,
        t_host_us: 1,
        host_nonce: [7; 16],
    });
    let before = nuc.stats();
    rogue.send(&sealed(&hijack, &key().hello_key()));
    let mut answer = [0u8; MAX_DATAGRAM];
    rogue
        .socket
        .set_read_timeout(Some(Duration::from_secs(2)))
        .unwrap();
    let (len, _) = rogue
        .socket
        .recv_from(&mut answer)
        .expect("the hello is answered");
    assert!(open(&mut answer[..len]).unwrap().is_hello());
    for seq in 1..=3 {
        rogue.send(&sealed(
            &far_setpoint(seq),
            &key().session_key(&[7; 16], &[0; 16]),
        ));
    }
    wait_read(&nuc, &before, 4);
    let st = nuc.stats();
    assert_eq!(st.hellos_answered - before.hellos_answered, 1);
    assert_eq!(st.bad_mac - before.bad_mac, 3);
    assert_eq!(st.sessions_opened, 1, "a hijack opened a session: {st:?}");

    // 5. Replays and old numbers: the session's own datagrams, captured on the wire and sent
    //    again. The capture: a genuine link talks to the NUC through a relay that keeps a copy
    //    of every host datagram (a sniffer on the path).
    let before = nuc.stats();
    let proxy = UdpSocket::bind("127.0.0.1:0").unwrap();
    let proxy_addr = proxy.local_addr().unwrap();
    proxy
        .set_read_timeout(Some(Duration::from_millis(5)))
        .unwrap();
    let forward = std::thread::spawn(move || {
        // Host ↔ NUC through the proxy; keep every host datagram.
        let mut host = None;
        let mut kept = Vec::new();
        let mut buf = [0u8; MAX_DATAGRAM + 1];
        let deadline = Instant::now() + Duration::from_secs(1);
        while Instant::now() < deadline {
            if let Ok((len, from)) = proxy.recv_from(&mut buf) {
                if from == addr {
                    if let Some(h) = host {
                        let _ = proxy.send_to(&buf[..len], h);
                    }
                } else {
                    host = Some(from);
                    kept.push(buf[..len].to_vec());
                    let _ = proxy.send_to(&buf[..len], addr);
                }
            }
            if kept.len() > 60 {
                break;
            }
        }
        (proxy, kept)
    });
    // The genuine link moves to the proxy (a second session replaces the first).
    drop(link);
    let mut link = RobotLink::connect(proxy_addr, &key()).unwrap();
    stream(&mut link, home, 0.03);
    let (proxy, kept) = forward.join().unwrap();
    assert!(kept.len() > 20, "captured {}", kept.len());
    let replay_from = |sock: &UdpSocket, datagrams: &[Vec<u8>]| {
        for d in datagrams {
            let _ = sock.send_to(d, addr);
        }
    };
    let seen = nuc.stats();
    // Replayed from the rogue's address, and from the proxy (the session's own address).
    replay_from(&rogue.socket, &kept[kept.len() - 10..]);
    replay_from(&proxy, &kept[kept.len() - 10..]);
    wait_read(&nuc, &seen, 20);
    let st = nuc.stats();
    // The hello among the captures (if any) is answered again; every command is stale.
    let stale = st.commands_stale - seen.commands_stale;
    assert!(stale >= 18, "stale {stale}: {st:?}");
    assert_eq!(st.sessions_opened - before.sessions_opened, 1);
    drop(link);
    drop(proxy);

    // 6. A flood of 100 000 datagrams (replays, forgeries, garbage) while a genuine session
    //    streams, then stops: the watchdog holds within its period after the last setpoint
    //    the NUC applied (the kernel may drop genuine datagrams when the flood fills the
    //    socket buffer: no program can prevent that, so holding is the right answer), and
    //    once the flood is over the session goes on.
    let mut link = RobotLink::connect(addr, &key()).unwrap();
    let before = nuc.stats();
    let flood_kinds = [
        kept[kept.len() - 1].clone(),
        zero_tag.clone(),
        sealed(
            &far_setpoint(u32::MAX),
            &wrong.session_key(&[1; 16], &[2; 16]),
        ),
        v1[..n].to_vec(),
    ];
    let flood = std::thread::spawn(move || {
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        let start = Instant::now();
        for i in 0..100_000usize {
            let _ = sock.send_to(&flood_kinds[i % flood_kinds.len()], addr);
        }
        start.elapsed()
    });
    let sent = stream_recording(&mut link, 0.1);
    let (held, holding) = loop {
        let s = link.latest().unwrap();
        if s.state.mode == ControllerMode::Holding && s.state.last_command_seq > 0 {
            let applied = sent
                .iter()
                .find(|(q, _)| *q == s.state.last_command_seq)
                .map(|(_, t)| *t);
            if let Some(t) = applied {
                break (t.elapsed(), s.state);
            }
        }
        assert!(
            sent.last().unwrap().1.elapsed() < Duration::from_secs(5),
            "the NUC never held during the flood"
        );
        sleep(Duration::from_micros(200));
    };
    let flood_in = flood.join().unwrap();
    assert!(holding.errors.contains(ErrorFlags::WATCHDOG));
    // Let the socket's queue drain, then read the counters.
    let mut last = 0;
    assert!(wait_until(Duration::from_secs(10), || {
        let d = nuc.stats().datagrams;
        let settled = d == last;
        last = d;
        sleep(Duration::from_millis(20));
        settled
    }));
    let st = nuc.stats();
    let read = st.datagrams - before.datagrams;
    println!(
        "flood: 100000 datagrams sent in {flood_in:?} ({:.0}/s); the NUC read {read} \
         ({} ticks at the drain limit); watchdog held {held:?} after sending the last setpoint \
         it applied; counters since start: decode {} wrong_version {} bad_mac {} no_session {} \
         stale {} wrong_peer {}; hellos answered {}, sessions opened {}, setpoints refused {}",
        100_000.0 / flood_in.as_secs_f64(),
        st.ticks_at_drain_limit,
        st.decode_errors,
        st.wrong_version,
        st.bad_mac,
        st.no_session,
        st.commands_stale,
        st.wrong_peer,
        st.hellos_answered,
        st.sessions_opened,
        st.setpoints_rejected,
    );
    assert!(held >= Duration::from_millis(50), "held after {held:?}");
    // Generous: a loaded 2-core machine; the promise (50 ms) is a benchmark's to measure.
    assert!(held < Duration::from_millis(250), "held after {held:?}");
    // The session survived: streaming again tracks.
    stream(&mut link, home, 0.05);
    assert_eq!(link.latest().unwrap().state.mode, ControllerMode::Tracking);
    // The arm never left home, no rogue setpoint reached the state machine.
    assert!(moved(&nuc) < 1e-3, "the arm moved {} m", moved(&nuc));
    assert_eq!(st.setpoints_rejected, 0, "{st:?}");
    assert!(link.latest().unwrap().state.refused_datagrams > 0);
}

/// Setpoints at the home pose at ~1 kHz for `secs`; each one's number and when it was sent.
fn stream_recording(link: &mut RobotLink, secs: f64) -> Vec<(u32, Instant)> {
    let start = Instant::now();
    let mut s = Smoother::new(SmootherConfig::default(), Seconds(0.0), home(), 0.0).unwrap();
    let mut sent = Vec::new();
    let mut next = start;
    while start.elapsed().as_secs_f64() < secs {
        let sp = s.step(Seconds(start.elapsed().as_secs_f64()));
        if let Ok(seq) = link.send_setpoint(&sp) {
            sent.push((seq, Instant::now()));
        }
        next += Duration::from_millis(1);
        sleep(next.saturating_duration_since(Instant::now()));
    }
    sent
}
