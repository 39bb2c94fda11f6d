//! The supervisor: a stale sensor holds the robot within one watchdog period, the hold is a
//! smooth stop, chunks are refused while holding, a stop request latches, robot faults hold.

mod motion_common;

use avp_host::motion::{MotionMode, Seconds};
use avp_host::safety::{ChunkError, HoldReason, SafetyConfig, Sensor, StopCause, Supervisor};
use avp_protocol::nuc_link::{ErrorFlags, RobotMode};
use motion_common::{action, check_step, chunk, down, home, Worst};
use nalgebra::Vector3;

/// Feeds every sensor at its usual rate up to `now`, except those in `silent`.
fn feed(sup: &mut Supervisor, now: f64, k: usize, silent: &[Sensor]) {
    let t = Seconds(now);
    if !silent.contains(&Sensor::RobotState) {
        sup.feed(Sensor::RobotState, t);
    }
    if k.is_multiple_of(10) && !silent.contains(&Sensor::Audio) {
        sup.feed(Sensor::Audio, t);
    }
    if k.is_multiple_of(33) && !silent.contains(&Sensor::PointCloud) {
        sup.feed(Sensor::PointCloud, t);
    }
}

fn moving_supervisor() -> Supervisor {
    let mut sup = Supervisor::new(SafetyConfig::default(), Seconds(0.0), home()).unwrap();
    for s in Sensor::ALL {
        sup.feed(s, Seconds(0.0));
    }
    sup.submit_chunk(&chunk(0.1, 30, |k| {
        action(
            Vector3::new(0.4 + 0.02 * (k + 1) as f64, 0.0, 0.3),
            down(),
            0.0,
        )
    }))
    .unwrap();
    sup
}

#[test]
fn stale_sensor_holds_within_one_watchdog_period_and_stops_smoothly() {
    for (sensor, max_age) in [
        (Sensor::PointCloud, 0.3),
        (Sensor::Audio, 0.2),
        (Sensor::RobotState, 0.05),
    ] {
        let mut sup = moving_supervisor();
        let config = *sup.smoother().config();
        let mut prev = *sup.smoother().last_setpoint();
        let mut worst = Worst::default();
        let mut last_fed = 0.0;
        let mut hold_at = None;
        for k in 1..=2000 {
            let now = k as f64 * 1e-3;
            let silent: &[Sensor] = if now > 0.5 { &[sensor] } else { &[] };
            feed(&mut sup, now, k, silent);
            if now <= 0.5
                && (sensor != Sensor::PointCloud || k % 33 == 0)
                && (sensor != Sensor::Audio || k % 10 == 0)
            {
                last_fed = now;
            }
            let sp = sup.step(Seconds(now));
            check_step(&prev, &sp, &config, &mut worst).unwrap();
            prev = sp;
            if hold_at.is_none() && sup.hold_reason().is_some() {
                hold_at = Some(now);
                assert!(
                    matches!(sup.hold_reason(), Some(HoldReason::Stale { sensor: s, .. }) if s == sensor)
                );
                assert!(sp.mode == MotionMode::Braking || sp.mode == MotionMode::Holding);
            }
        }
        let hold_at = hold_at.expect("the watchdog fired");
        // Within one watchdog period of the last sample (plus the one cycle that notices).
        assert!(
            hold_at - last_fed <= max_age + 1.001e-3,
            "{sensor}: hold at {hold_at}, last sample {last_fed}"
        );
        assert!(hold_at - last_fed > max_age, "{sensor}: held early");
        assert_eq!(
            sup.smoother().mode(),
            MotionMode::Holding,
            "{sensor} came to rest"
        );
        let reason = sup.hold_reason().unwrap().to_string();
        assert!(
            reason.starts_with(&format!("{sensor} stale for ")),
            "{reason}"
        );
        let refused = sup.submit_chunk(&chunk(2.1, 8, |_| action(home().position, down(), 0.0)));
        assert!(matches!(
            refused,
            Err(ChunkError::Holding(HoldReason::Stale { .. }))
        ));
    }
}

#[test]
fn hold_clears_when_the_sensor_recovers() {
    let mut sup = moving_supervisor();
    for k in 1..=400 {
        let now = k as f64 * 1e-3;
        feed(&mut sup, now, k, &[Sensor::RobotState]);
        sup.step(Seconds(now));
    }
    assert!(sup.hold_reason().is_some());
    for k in 401..=420 {
        let now = k as f64 * 1e-3;
        for s in Sensor::ALL {
            sup.feed(s, Seconds(now));
        }
        sup.step(Seconds(now));
    }
    assert_eq!(sup.hold_reason(), None);
    let p = sup.smoother().last_setpoint().pose.position;
    sup.submit_chunk(&chunk(0.5, 8, |_| action(p, down(), 0.0)))
        .unwrap();
}

#[test]
fn stop_request_latches_and_robot_faults_hold() {
    let mut sup = moving_supervisor();
    let stop = sup.stop_handle();
    for k in 1..=100 {
        let now = k as f64 * 1e-3;
        feed(&mut sup, now, k, &[]);
        if k == 50 {
            stop.request(StopCause::CtrlC);
        }
        sup.step(Seconds(now));
    }
    assert_eq!(sup.hold_reason(), Some(HoldReason::Stop(StopCause::CtrlC)));
    assert_eq!(
        sup.hold_reason().unwrap().to_string(),
        "stop requested by Ctrl-C"
    );

    let mut sup = moving_supervisor();
    for k in 1..=20 {
        feed(&mut sup, k as f64 * 1e-3, k, &[]);
        sup.step(Seconds(k as f64 * 1e-3));
    }
    sup.report_robot(ErrorFlags::REFLEX | ErrorFlags::WATCHDOG, RobotMode::Error);
    sup.step(Seconds(0.021));
    assert_eq!(
        sup.hold_reason(),
        Some(HoldReason::RobotFault(ErrorFlags::REFLEX))
    );
    assert_eq!(
        sup.hold_reason().unwrap().to_string(),
        "robot fault: reflex"
    );
    sup.report_robot(ErrorFlags::NONE, RobotMode::Holding);
    sup.step(Seconds(0.022));
    assert_eq!(sup.hold_reason(), None);
}
