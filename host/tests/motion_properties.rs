//! Property test: over thousands of random and adversarial chunks (jumps, NaN, ±huge values,
//! tiny and huge time gaps, rotations near π, repeated chunks, stale timestamps, holds, clock
//! jitter and stalls), every setpoint stays within the velocity, acceleration and jerk limits of
//! every axis (tolerances in `motion_common`), inside the workspace and the gripper range, and
//! nothing panics. Invalid chunks are refused, never executed.

mod motion_common;

use avp_host::motion::{
    Action, MotionMode, Seconds, Smoother, SmootherConfig, TimedAction, TimedActions,
};
use motion_common::{check_step, down, home, Worst};
use nalgebra::{UnitQuaternion, Vector3};
use proptest::prelude::*;
use proptest::test_runner::{Config, FileFailurePersistence, TestRunner};
use std::f64::consts::PI;

/// How a chunk's position is drawn.
#[derive(Debug, Clone)]
enum Place {
    /// Inside the workspace.
    Inside([f64; 3]),
    /// Outside the box but within the plausibility margin (clamped).
    NearOutside([f64; 3]),
    /// A single component set to a pathological value (rejected).
    Pathological(usize, f32),
}

/// How a chunk's orientation is drawn.
#[derive(Debug, Clone)]
enum Turn {
    /// Axis-angle, angle in [0, π].
    AxisAngle([f64; 3], f64),
    /// Exactly π, or a hair either side of it.
    NearPi([f64; 3], f64),
    /// A corrupted 6-D component.
    Corrupt(usize, f32),
}

#[derive(Debug, Clone)]
struct ChunkSpec {
    /// Start time relative to now (negative: partly or wholly stale).
    offset: f64,
    /// Spacing between actions.
    spacing: f64,
    len: usize,
    place: Place,
    /// Per-action position jump (m).
    jump: [f64; 3],
    turn: Turn,
    /// Rotation added per action (rad about z): rotations sweep through ±π.
    spin: f64,
    closure: f64,
    /// Resend the previous chunk instead.
    repeat: bool,
    /// Call hold() before this chunk.
    hold: bool,
    /// Steps to run after the chunk, and their period.
    steps: usize,
    dt: f64,
}

fn pathological() -> impl Strategy<Value = f32> {
    prop_oneof![
        Just(f32::NAN),
        Just(f32::INFINITY),
        Just(f32::NEG_INFINITY),
        Just(1e30f32),
        Just(-1e30f32),
        Just(f32::MAX),
    ]
}

fn place() -> impl Strategy<Value = Place> {
    prop_oneof![
        6 => (0.20..0.85f64, -0.5..0.5f64, 0.02..0.70f64).prop_map(|(x, y, z)| Place::Inside([x, y, z])),
        2 => (-0.05..1.1f64, -0.74..0.74f64, -0.22..0.94f64).prop_map(|(x, y, z)| Place::NearOutside([x, y, z])),
        1 => (0..3usize, pathological()).prop_map(|(i, v)| Place::Pathological(i, v)),
    ]
}

fn axis() -> impl Strategy<Value = [f64; 3]> {
    prop::array::uniform3(-1.0..1.0f64).prop_filter("non-zero axis", |a| {
        a.iter().map(|x| x * x).sum::<f64>() > 1e-3
    })
}

fn turn() -> impl Strategy<Value = Turn> {
    prop_oneof![
        5 => (axis(), 0.0..PI).prop_map(|(a, t)| Turn::AxisAngle(a, t)),
        3 => (axis(), prop_oneof![Just(0.0), Just(1e-9), Just(-1e-9), -1e-3..1e-3f64]).prop_map(|(a, e)| Turn::NearPi(a, e)),
        1 => (3..9usize, pathological()).prop_map(|(i, v)| Turn::Corrupt(i, v)),
    ]
}

fn chunk_spec() -> impl Strategy<Value = ChunkSpec> {
    let timing = (
        prop_oneof![3 => 0.0..0.1f64, 1 => -0.5..0.0f64, 1 => Just(-100.0), 1 => 0.1..3.0f64],
        prop_oneof![6 => Just(0.1), 2 => 0.05..0.2f64, 1 => Just(1e-6), 1 => Just(1e-3), 1 => Just(30.0), 1 => Just(1e5)],
        1..12usize,
    );
    let shape = (
        place(),
        prop_oneof![3 => Just([0.0; 3]), 2 => prop::array::uniform3(-0.05..0.05f64), 1 => prop::array::uniform3(-0.6..0.6f64)],
        turn(),
        prop_oneof![3 => Just(0.0), 1 => -0.8..0.8f64],
        prop_oneof![4 => 0.0..1.0f64, 1 => Just(0.0), 1 => Just(1.0), 1 => -0.4..1.4f64, 1 => Just(f64::NAN)],
    );
    let run = (
        prop::bool::weighted(0.1),
        prop::bool::weighted(0.05),
        1..80usize,
        prop_oneof![8 => Just(1e-3), 1 => 1e-4..2e-3f64, 1 => Just(0.03), 1 => Just(0.0), 1 => Just(-1e-3)],
    );
    (timing, shape, run).prop_map(
        |(
            (offset, spacing, len),
            (place, jump, turn, spin, closure),
            (repeat, hold, steps, dt),
        )| ChunkSpec {
            offset,
            spacing,
            len,
            place,
            jump,
            turn,
            spin,
            closure,
            repeat,
            hold,
            steps,
            dt,
        },
    )
}

fn build(spec: &ChunkSpec, now: f64) -> TimedActions {
    let base_r = match &spec.turn {
        Turn::AxisAngle(a, t) => {
            UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(Vector3::from(*a)), *t)
        }
        Turn::NearPi(a, e) => UnitQuaternion::from_axis_angle(
            &nalgebra::Unit::new_normalize(Vector3::from(*a)),
            PI + e,
        ),
        Turn::Corrupt(..) => down(),
    };
    let base_p = match &spec.place {
        Place::Inside(p) | Place::NearOutside(p) => Vector3::from(*p),
        Place::Pathological(..) => Vector3::new(0.5, 0.0, 0.3),
    };
    let actions = (0..spec.len)
        .map(|k| {
            let kf = k as f64;
            let p = base_p + Vector3::from(spec.jump) * kf;
            let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), spec.spin * kf) * base_r;
            let mut a: Action = motion_common::action(p, r, spec.closure);
            if let Place::Pathological(i, v) = spec.place {
                a[i] = v;
            }
            if let Turn::Corrupt(i, v) = spec.turn {
                a[i] = v;
            }
            a
        })
        .collect::<Vec<_>>();
    TimedActions {
        actions: actions
            .iter()
            .enumerate()
            .map(|(k, &action)| TimedAction {
                t: Seconds(now + spec.offset + k as f64 * spec.spacing),
                action,
            })
            .collect(),
    }
}

fn run_episode(specs: &[ChunkSpec]) -> Result<(usize, Worst), TestCaseError> {
    let config = SmootherConfig::default();
    let mut s = Smoother::new(config, Seconds(0.0), home()).unwrap();
    let mut prev = *s.last_setpoint();
    let mut now = 0.0;
    let mut last_chunk: Option<TimedActions> = None;
    let mut worst = Worst::default();
    let mut chunks = 0;
    for spec in specs {
        if spec.hold {
            s.hold();
        }
        let chunk = match (&last_chunk, spec.repeat) {
            (Some(c), true) => c.clone(),
            _ => build(spec, now),
        };
        chunks += 1;
        let before = *s.stats();
        let verdict = s.set_chunk(&chunk);
        let invalid = matches!(spec.place, Place::Pathological(..))
            || matches!(spec.turn, Turn::Corrupt(..))
            || spec.closure.is_nan();
        if invalid && !spec.repeat {
            prop_assert!(verdict.is_err(), "an invalid chunk was accepted: {spec:?}");
            prop_assert_eq!(s.stats().chunks_rejected, before.chunks_rejected + 1);
        }
        last_chunk = Some(chunk);
        for _ in 0..spec.steps {
            now += spec.dt;
            let sp = s.step(Seconds(now));
            let finite = sp.pose.is_finite()
                && sp.pose.closure.is_finite()
                && sp
                    .velocity
                    .linear
                    .iter()
                    .chain(sp.velocity.angular.iter())
                    .all(|v| v.is_finite());
            prop_assert!(finite, "non-finite setpoint {sp:?}");
            if let Err(e) = check_step(&prev, &sp, &config, &mut worst) {
                return Err(TestCaseError::fail(format!(
                    "{e}; mode {:?}; spec {spec:?}",
                    sp.mode
                )));
            }
            prev = sp;
        }
    }
    let st = s.stats();
    prop_assert_eq!(st.safety_net_clamps, 0, "the safety net fired: {:?}", st);
    // Ruckig's community edition very occasionally finds no profile for an adversarial input
    // (ErrorExecutionTimeCalculation, about once in 10⁵ calculations here); that cycle brakes
    // instead, within the limits checked above. It must stay rare.
    prop_assert!(
        st.plan_failures * 1000 <= st.plans.max(1),
        "Ruckig failed often: {:?}",
        st
    );
    // Drain: a final hold always comes to rest.
    s.hold();
    for _ in 0..3000 {
        now += 1e-3;
        let sp = s.step(Seconds(now));
        check_step(&prev, &sp, &config, &mut worst).map_err(TestCaseError::fail)?;
        prev = sp;
    }
    prop_assert_eq!(s.mode(), MotionMode::Holding);
    Ok((chunks, worst))
}

#[test]
fn smoothed_setpoints_respect_limits_for_adversarial_chunks() {
    // 48 episodes keep CI short; `PROPTEST_CASES=2000` soaks.
    let cases = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|c| c.parse().ok())
        .unwrap_or(48);
    // Failures are saved to, and the committed seeds replayed first from,
    // host/proptest-regressions/motion_properties.txt (tests run in the package folder). Each
    // seed was found by this test against a deliberately broken governor
    // (`ruckig_smoother::can_stop_inside`), shrunk by proptest, and passes on the real code:
    // - `cc e77eb30a…`: da3275d's bug put back, braking checked only where it comes to rest
    //   (and the closed-form bound ignoring an acceleration against the motion); from the
    //   workspace corner the brake turns past the wall, the safety net snaps the gripper and
    //   its jerk reaches 1.02–1.4× the limit. The broken loop below fails on it too.
    // - `cc 1a23849e…`: an off-by-one mutation, the governor's per-axis loops running over
    //   `0..N - 1` (the last axis, z or the gripper, never checked): gripper acceleration
    //   8–14× its limit when the net snaps it.
    let mut runner = TestRunner::new(Config {
        cases,
        failure_persistence: Some(Box::new(FileFailurePersistence::Direct(
            "proptest-regressions/motion_properties.txt",
        ))),
        ..Config::default()
    });
    let total = std::cell::Cell::new(0usize);
    let worst = std::cell::Cell::new(Worst::default());
    runner
        .run(&prop::collection::vec(chunk_spec(), 40..80), |specs| {
            let (n, w) = run_episode(&specs)?;
            total.set(total.get() + n);
            let mut all = worst.get();
            all.velocity = all.velocity.max(w.velocity);
            all.acceleration = all.acceleration.max(w.acceleration);
            all.jerk = all.jerk.max(w.jerk);
            worst.set(all);
            Ok(())
        })
        .unwrap();
    let w = worst.get();
    println!(
        "{} chunks in {cases} episodes; worst fraction of the limits: velocity {:.4}, acceleration {:.4}, jerk {:.4}",
        total.get(),
        w.velocity,
        w.acceleration,
        w.jerk
    );
    assert!(total.get() >= 2000, "only {} chunks", total.get());
}
