//! The smoother's behaviour on purpose-built chunks: continuity across chunk boundaries,
//! orientation on the manifold (large rotations, the ±π wrap), holds, stale and refused chunks,
//! the workspace, and the raw-vs-Ruckig jerk figure.

mod motion_common;

use avp_host::motion::bench::{boundary_jerk, scenario_chunks, Scenario};
use avp_host::motion::{MotionMode, Seconds, Setpoint, Smoother, SmootherConfig};
use avp_host::safety::ChunkError;
use motion_common::{action, check_step, chunk, down, home, Worst};
use nalgebra::{UnitQuaternion, Vector3};
use std::f64::consts::PI;

fn smoother() -> Smoother {
    Smoother::new(SmootherConfig::default(), Seconds(0.0), home()).unwrap()
}

/// Steps `s` at 1 kHz from `from` to `to` (s), checking every step against the limits.
fn run(s: &mut Smoother, from: f64, to: f64) -> Vec<Setpoint> {
    let config = *s.config();
    let mut prev = *s.last_setpoint();
    let mut worst = Worst::default();
    let n = ((to - from) * 1000.0).round() as usize;
    (1..=n)
        .map(|k| {
            let sp = s.step(Seconds(from + k as f64 * 1e-3));
            check_step(&prev, &sp, &config, &mut worst).unwrap();
            prev = sp;
            sp
        })
        .collect()
}

#[test]
fn chunk_boundaries_are_continuous_in_position_velocity_and_acceleration() {
    let mut s = smoother();
    // Chunk 1 moves +x at 0.1 m/s; chunk 2, arriving mid-way, jumps 3 cm sideways and reverses.
    let c1 = chunk(0.1, 9, |k| {
        action(
            Vector3::new(0.5 + 0.01 * (k + 1) as f64, 0.0, 0.3),
            down(),
            0.0,
        )
    });
    s.set_chunk(&c1).unwrap();
    let before = run(&mut s, 0.0, 0.45);
    let c2 = chunk(0.55, 9, |k| {
        action(Vector3::new(0.55 - 0.01 * k as f64, 0.03, 0.3), down(), 1.0)
    });
    let report = s.set_chunk(&c2).unwrap();
    assert_eq!(
        (report.executed, report.dropped_stale, report.ignored),
        (8, 0, 0)
    );
    let after = run(&mut s, 0.45, 2.0);
    let (a, b) = (before.last().unwrap(), after[0]);
    let l = SmootherConfig::default().limits.translation;
    let dt = 1e-3;
    for i in 0..3 {
        assert!((b.pose.position[i] - a.pose.position[i]).abs() <= l.velocity * dt * 1.000_001);
        assert!(
            (b.velocity.linear[i] - a.velocity.linear[i]).abs() <= l.acceleration * dt * 1.000_001
        );
        assert!(
            (b.acceleration.linear[i] - a.acceleration.linear[i]).abs() <= l.jerk * dt * 1.000_001
        );
    }
    // The reported velocity is the derivative of the positions (trapezoid rule, O(j·dt²)).
    for w in after.windows(2) {
        let fd = (w[1].pose.position - w[0].pose.position) / dt;
        let mid = (w[1].velocity.linear + w[0].velocity.linear) / 2.0;
        assert!((fd - mid).norm() < l.jerk * dt * dt, "{fd} vs {mid}");
    }
    // It gets to the new chunk's end and stops there.
    let end = after.last().unwrap();
    assert!(
        (end.pose.position - Vector3::new(0.48, 0.03, 0.3)).norm() < 1e-6,
        "{:?}",
        end.pose.position
    );
    assert_eq!(end.mode, MotionMode::Holding);
    assert!((end.pose.closure - 1.0).abs() < 1e-9);
}

#[test]
fn tracks_a_feasible_chunk_closely() {
    let mut s = smoother();
    let c = chunk(0.1, 9, |k| {
        action(
            Vector3::new(0.5 + 0.005 * (k + 1) as f64, 0.0, 0.3),
            down(),
            0.0,
        )
    });
    s.set_chunk(&c).unwrap();
    let sps = run(&mut s, 0.0, 1.2);
    // At each action's time after the start-up transient, within 2 mm of it.
    for k in 2..8 {
        let sp = sps[(100 * (k + 1)) - 1];
        let want = 0.5 + 0.005 * (k + 1) as f64;
        assert!(
            (sp.pose.position.x - want).abs() < 2e-3,
            "action {k}: {} vs {want}",
            sp.pose.position.x
        );
    }
}

#[test]
fn large_rotation_respects_angular_limits_and_arrives() {
    let mut s = smoother();
    let target = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 3.0) * down();
    s.set_chunk(&chunk(0.1, 1, |_| action(home().position, target, 0.0)))
        .unwrap();
    let sps = run(&mut s, 0.0, 5.0);
    let end = sps.last().unwrap();
    assert!(end.pose.orientation.angle_to(&target) < 1e-6);
    let peak = sps
        .iter()
        .map(|s| s.velocity.angular.amax())
        .fold(0.0, f64::max);
    assert!(
        peak > 0.9,
        "should reach near the 1 rad/s limit, got {peak}"
    );
}

#[test]
fn rotation_through_the_pi_wrap_keeps_turning_one_way() {
    // Yaw from 2.9 rad to 3.5 rad (past π, where rotation vectors wrap to −π) in 8 steps.
    let mut s = Smoother::new(
        SmootherConfig::default(),
        Seconds(0.0),
        avp_host::motion::Pose::new(
            home().position,
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 2.9),
            0.0,
        ),
    )
    .unwrap();
    let yaw = |k: usize| {
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 2.9 + 0.075 * (k + 1) as f64)
    };
    s.set_chunk(&chunk(0.1, 9, |k| action(home().position, yaw(k), 0.0)))
        .unwrap();
    let sps = run(&mut s, 0.0, 2.0);
    // Until the last executed action (0.8 s); after it the reference stops dead and the arm,
    // still turning, overshoots a little and comes back.
    for sp in sps.iter().filter(|sp| sp.t.0 <= 0.8) {
        assert!(
            sp.velocity.angular.z >= -1e-9,
            "turned back at t = {}",
            sp.t.0
        );
        assert!(sp.velocity.angular.xy().norm() < 1e-9);
    }
    let end = sps.last().unwrap();
    assert!(end.pose.orientation.angle_to(&yaw(7)) < 1e-6);
}

#[test]
fn target_exactly_pi_away_does_not_dither() {
    let mut s = smoother();
    let flipped = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), PI) * down();
    s.set_chunk(&chunk(0.1, 1, |_| action(home().position, flipped, 0.0)))
        .unwrap();
    let sps = run(&mut s, 0.0, 5.0);
    let dist: Vec<f64> = sps
        .iter()
        .map(|sp| sp.pose.orientation.angle_to(&flipped))
        .collect();
    assert!(
        dist.windows(2).all(|w| w[1] <= w[0] + 1e-9),
        "the remaining angle must only shrink"
    );
    assert!(dist.last().unwrap() < &1e-6);
}

#[test]
fn hold_decelerates_within_limits_and_stays() {
    let mut s = smoother();
    s.set_chunk(&chunk(0.1, 9, |k| {
        action(
            Vector3::new(0.5 + 0.04 * (k + 1) as f64, 0.0, 0.3),
            down(),
            0.0,
        )
    }))
    .unwrap();
    let moving = run(&mut s, 0.0, 0.5);
    assert!(moving.last().unwrap().velocity.linear.x > 0.3);
    s.hold();
    let stopping = run(&mut s, 0.5, 1.0);
    let l = SmootherConfig::default().limits.translation;
    // v/a + a/j bounds the time of a jerk-limited stop from v at zero initial acceleration; allow
    // for the acceleration it had.
    let bound = l.velocity / l.acceleration + 2.0 * l.acceleration / l.jerk;
    let rest = stopping
        .iter()
        .position(|sp| sp.mode == MotionMode::Holding)
        .expect("came to rest");
    assert!(
        (rest as f64) * 1e-3 <= bound + 1e-3,
        "rest after {rest} ms, bound {bound} s"
    );
    let held = stopping[rest];
    assert!(stopping[rest..]
        .iter()
        .all(|sp| sp.pose == held.pose && sp.velocity.linear == Vector3::zeros()));
}

#[test]
fn stale_actions_are_dropped_and_all_stale_chunks_refused() {
    let mut s = smoother();
    run(&mut s, 0.0, 0.35);
    let c = chunk(0.0, 9, |k| {
        action(Vector3::new(0.5, 0.01 * k as f64, 0.3), down(), 0.0)
    });
    let report = s.set_chunk(&c).unwrap();
    assert_eq!(report.dropped_stale, 4); // 0, 0.1, 0.2, 0.3 are past at 0.35
    let old = chunk(0.0, 3, |_| action(home().position, down(), 0.0));
    assert_eq!(s.set_chunk(&old), Err(ChunkError::AllStale { dropped: 3 }));
    assert_eq!(s.stats().stale_actions, 7);
}

#[test]
fn refused_chunk_keeps_the_previous_plan() {
    let mut s = smoother();
    s.set_chunk(&chunk(0.1, 9, |k| {
        action(
            Vector3::new(0.5 + 0.01 * (k + 1) as f64, 0.0, 0.3),
            down(),
            0.0,
        )
    }))
    .unwrap();
    run(&mut s, 0.0, 0.3);
    let mut bad = chunk(0.35, 9, |_| {
        action(Vector3::new(0.3, 0.3, 0.3), down(), 0.0)
    });
    bad.actions[5].action[7] = f32::NAN;
    assert!(matches!(
        s.set_chunk(&bad),
        Err(ChunkError::InvalidAction { index: 5, .. })
    ));
    let sps = run(&mut s, 0.3, 2.0);
    assert!((sps.last().unwrap().pose.position - Vector3::new(0.58, 0.0, 0.3)).norm() < 1e-6);
}

#[test]
fn targets_beyond_the_wall_stop_at_the_wall() {
    let mut s = smoother();
    // Full speed towards +x, targets 20 cm past the 0.85 m wall.
    s.set_chunk(&chunk(0.1, 9, |k| {
        action(
            Vector3::new(0.6 + 0.05 * (k + 1) as f64, 0.0, 0.3),
            down(),
            0.0,
        )
    }))
    .unwrap();
    let sps = run(&mut s, 0.0, 3.0);
    let max_x = sps.iter().map(|sp| sp.pose.position.x).fold(0.0, f64::max);
    assert!(max_x <= 0.85 + 1e-9);
    assert!((sps.last().unwrap().pose.position.x - 0.85).abs() < 1e-6);
    assert_eq!(s.stats().safety_net_clamps, 0);
    assert!(s.stats().clamped_actions > 0);
}

#[test]
fn governor_brakes_when_a_new_chunk_points_at_a_near_wall() {
    let mut s = smoother();
    s.set_chunk(&chunk(0.1, 9, |k| {
        action(
            Vector3::new(0.5 + 0.06 * (k + 1) as f64, 0.0, 0.3),
            down(),
            0.0,
        )
    }))
    .unwrap();
    run(&mut s, 0.0, 0.7);
    // Moving fast near the wall; the next chunk asks to keep going out at speed.
    let x = s.last_setpoint().pose.position.x;
    s.set_chunk(&chunk(0.71, 9, |k| {
        action(
            Vector3::new(x + 0.025 * (k + 1) as f64, 0.0, 0.3),
            down(),
            0.0,
        )
    }))
    .unwrap();
    let sps = run(&mut s, 0.7, 2.0);
    assert!(sps.iter().all(|sp| sp.pose.position.x <= 0.85 + 1e-9));
    assert_eq!(s.stats().safety_net_clamps, 0);
}

#[test]
fn ruckig_has_far_less_boundary_jerk_than_raw_execution() {
    let r = boundary_jerk(&Scenario {
        chunks: 6,
        ..Scenario::default()
    });
    println!("{r}");
    let limits = SmootherConfig::default().limits;
    // Per-axis jerk ≤ 1000 m/s³, so the vector norm ≤ √3 · 1000.
    assert!(r.ruckig.max <= limits.translation.jerk * 3f64.sqrt() * 1.001);
    assert!(r.raw.max > 10.0 * r.ruckig.max, "{r}");
    assert!(r.max_deviation < 0.02, "{r}");
    assert_eq!(scenario_chunks(&Scenario::default(), 8).len(), 20);
}
