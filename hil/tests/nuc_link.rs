//! UDP round trip: the host's `robot_link` against the emulated NUC, with the smoother in the
//! loop; loss and reordering counters; the NUC's 50 ms watchdog; the resume rule. Every check
//! waits for the state it expects under a deadline. The rogue sender is `nuc_rogue.rs`.

use avp_testkit::wait_until;
use std::thread::sleep;
use std::time::{Duration, Instant};

use avp_emulators::nuc::{EmulatedNuc, FirstOrderRobot, LinkFaults, NucConfig};
use avp_host::motion::{Pose, Seconds, Smoother, SmootherConfig, TimedActions};
use avp_host::robot_link::{Psk, RobotLink};
use avp_protocol::nuc_link::{ErrorFlags, Refusal, RobotMode};
use nalgebra::{UnitQuaternion, Vector3};

fn key() -> Psk {
    Psk::from_bytes([0x5a; 32])
}

fn home() -> Pose {
    Pose::new(
        Vector3::new(0.5, 0.0, 0.3),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        0.0,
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

/// What [`stream`] did.
struct Streamed {
    smoother: Smoother,
    /// When the last setpoint was sent.
    last_sent: Instant,
    /// Whether a state acknowledging one of these setpoints said `Tracking`.
    tracked: bool,
}

/// Streams smoother setpoints at ~1 kHz for `secs`, towards `goal`, and on until a state
/// acknowledging one of them said `Tracking` (however slow the machine; at most 10 s).
fn stream(link: &mut RobotLink, goal: Vector3<f64>, secs: f64) -> Streamed {
    let start = Instant::now();
    let t0 = Seconds(0.0);
    let mut s = Smoother::new(SmootherConfig::default(), t0, home()).unwrap();
    let a = Pose::new(goal, home().orientation, 0.5).to_vec10();
    s.set_chunk(&TimedActions::uniform(Seconds(0.1), Seconds(0.1), &[a]))
        .unwrap();
    let mut next = start;
    let mut sent = start;
    let (mut first, mut tracked) = (None, false);
    while (start.elapsed().as_secs_f64() < secs || !tracked)
        && start.elapsed() < Duration::from_secs(10)
    {
        let sp = s.step(Seconds(start.elapsed().as_secs_f64()));
        let seq = link.send_setpoint(&sp).unwrap();
        let first = *first.get_or_insert(seq);
        sent = Instant::now();
        tracked |= link.latest().is_some_and(|r| {
            r.state.last_command_seq >= first && r.state.mode == RobotMode::Tracking
        });
        next += Duration::from_millis(1);
        sleep(next.saturating_duration_since(Instant::now()));
    }
    Streamed {
        smoother: s,
        last_sent: sent,
        tracked,
    }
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
    assert_eq!(first.state.mode, RobotMode::Holding);
    let goal = Vector3::new(0.52, 0.01, 0.3);
    let streamed = stream(&mut link, goal, 0.6);
    assert!(streamed.tracked, "no state said Tracking while streaming");
    // The arm reaches the goal (it holds there once the watchdog fires).
    let near_goal = |r: &avp_host::robot_link::ReceivedState| {
        r.pose().is_some_and(|pose| {
            (pose.position - goal).norm() < 2e-3 && (pose.closure - 0.5).abs() < 0.05
        })
    };
    assert!(
        wait_until(Duration::from_secs(2), || link
            .latest()
            .is_some_and(|r| near_goal(&r))),
        "robot at {:?}",
        link.latest().and_then(|r| r.pose())
    );
    let last = link.latest().unwrap();
    assert!(last.state.last_command_seq > 300);
    let c = link.counters();
    println!("link counters: {c:?}; nuc: {:?}", nuc.stats());
    assert!(c.states_received > 300, "{c:?}");
    assert_eq!(c.decode_errors, 0);
    assert!(nuc.stats().setpoints_applied > 300);
    // Age for the watchdog: fresh, as states keep coming (the NUC streams them, holding).
    let age = || link.state_age(avp_protocol::host_time::now_us()).unwrap();
    assert!(
        wait_until(Duration::from_secs(2), || age() < Duration::from_millis(50)),
        "{:?}",
        age()
    );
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
    // Until the NUC has dropped and reordered enough to count (however slow the machine).
    let enough = |n: avp_emulators::nuc::NucStats| n.states_dropped > 20 && n.states_reordered > 20;
    let start = Instant::now();
    while !enough(nuc.stats()) {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "{:?}",
            nuc.stats()
        );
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
    let streamed = stream(&mut link, Vector3::new(0.51, 0.0, 0.3), 0.15);
    let (s, stopped) = (streamed.smoother, streamed.last_sent);
    assert!(streamed.tracked, "no state said Tracking while streaming");
    assert!(
        wait_until(Duration::from_secs(2), || link
            .latest()
            .is_some_and(|r| r.state.mode == RobotMode::Holding)),
        "the NUC never held"
    );
    let held = stopped.elapsed();
    // Generous both ways: on a loaded machine our clock read after the last send can come late,
    // and the emulated NUC's 1 kHz ticks catch up in a burst after it was descheduled (48.0 ms
    // read beside a build). The 50 ms rule itself is tested in core.rs, the hold's latency by
    // `avp-hil bench realtime`.
    assert!(
        held >= Duration::from_millis(40),
        "held after {held:?}: too early"
    );
    assert!(held < Duration::from_secs(1), "held after {held:?}");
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
    assert_eq!(st.mode, RobotMode::Holding);
    assert!(st.errors.contains(ErrorFlags::SETPOINT_REJECTED));
    assert_eq!(st.refusal, Refusal::ResumeTooFar);
    link.send_setpoint(s.last_setpoint()).unwrap();
    assert!(
        wait_until(Duration::from_secs(2), || link
            .latest()
            .is_some_and(|s| s.state.mode == RobotMode::Tracking)),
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
    let age = || link.state_age(avp_protocol::host_time::now_us()).unwrap();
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
