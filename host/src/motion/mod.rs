//! Motion smoothing: from the policy's 10 Hz action chunks to jerk-limited setpoints at the
//! streaming rate (1 kHz by default) for the NUC.
//!
//! # Method
//!
//! 1. **Reference.** The first N_a = 8 actions of a chunk, each stamped with the host time it is
//!    meant for, become knots of a reference trajectory; actions already in the past are
//!    dropped. The first knot is the current setpoint (with its velocity), so a new chunk
//!    starts where the robot is. Knot velocities are central differences of the neighbouring
//!    knots (the last executed knot uses action N_a + 1 when the chunk has one, else it stops);
//!    between knots the reference is a cubic Hermite spline, in ℝ³ for position and closure and
//!    in the tangent space of the earlier knot for orientation (`R(s) = exp(h(s)) · R_k`). After
//!    its last knot the reference stands still.
//! 2. **Ruckig, online.** Every cycle (1 kHz), each group's Ruckig instance plans a
//!    time-optimal, jerk-limited trajectory from the current setpoint state (position,
//!    velocity, acceleration) to a **position target with a target velocity** taken from the
//!    reference, and the setpoint is that trajectory one cycle later. The target is the
//!    reference at the *interception* lookahead `L` (the plan's duration equals `L`: it meets
//!    the reference when the reference gets there; see `Group::intercept`), which avoids both
//!    backing away for a run-up (aiming at the reference *now*) and leading it (aiming a fixed
//!    time ahead). Because every plan starts from the exact current state, position, velocity
//!    and acceleration are continuous at chunk boundaries, on rejected chunks and at holds, and
//!    velocity, acceleration and jerk never exceed [`Limits`]. Translation, rotation and
//!    gripper are three Ruckig instances (time-synchronised within a group, independent across
//!    groups, so a slow gripper does not slow the arm).
//! 3. **Orientation on the manifold.** Rotation is planned as a base-frame rotation vector `φ`
//!    relative to the current setpoint orientation `R_c` (`R = exp(φ) R_c`), re-anchored every
//!    cycle, so `φ = 0` at the start of each plan and `φ̇ = ω`, `φ̈ = ω̇` there exactly; the
//!    target is `log(R_ref R_c⁻¹)` (angle ≤ π, the side chosen sticky at ±π, see
//!    [`rotation::log_hinted`]) with rate `J_l⁻¹ ω_ref`. No quaternion component is ever
//!    interpolated, and the rotation-vector chart never has to cover more than one cycle's motion,
//!    so there is no wrap at ±π.
//! 4. **Safety inside the loop** ([`crate::safety`]): actions are validated (finite, in range,
//!    a proper 6-D rotation) before anything is planned; targets are clamped into the workspace
//!    box with their outward velocity capped to what can still stop at the wall; and a governor
//!    checks every cycle that the next setpoint can still brake to rest without leaving the box
//!    on the way (a hard deceleration from a slow speed turns back before it rests), braking
//!    now otherwise. The final clamp of the setpoint into the box is a net that the tests show
//!    never catches anything.
//!
//! Units: SI; poses in the robot base frame; limits per axis (see [`limits`]).
pub mod bench;
mod group;
pub mod limits;
pub mod raw;
mod reference;
pub mod rotation;
pub mod ruckig_smoother;

use std::ops::{Add, Sub};

use nalgebra::Vector3;

pub use limits::{AxisLimits, Limits, LimitsError, PANDA_MAX};
pub use ruckig_smoother::{
    ChunkReport, MotionMode, Smoother, SmootherConfig, SmootherError, SmootherStats,
};

/// Width of a state or action vector: position (3), 6-D rotation (6), closure (1); the
/// layout's one definition is `avp_protocol::layout`.
pub const ACTION_DIM: usize = avp_protocol::layout::STATE_DIM;
/// One policy action in the 10-D layout (the root ARCHITECTURE.md, "Contracts").
pub type Action = [f32; ACTION_DIM];
/// Actions of a chunk that are executed (N_a).
pub const EXECUTED_ACTIONS: usize = 8;
/// Control period of the policy: action k of a chunk is meant for t0 + k · 100 ms.
pub const CONTROL_PERIOD: Seconds = Seconds(0.1);

/// A time or duration on the host clock, in seconds (host time: since the host epoch of
/// [`avp_protocol::host_time`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, PartialOrd)]
pub struct Seconds(pub f64);

impl Seconds {
    /// From host microseconds.
    pub fn from_us(us: u64) -> Self {
        Self(us as f64 * 1e-6)
    }

    /// To host microseconds (saturating at 0 and `u64::MAX`; NaN gives 0).
    pub fn as_us(self) -> u64 {
        (self.0 * 1e6).round().clamp(0.0, u64::MAX as f64) as u64
    }

    /// The value in seconds.
    pub fn secs(self) -> f64 {
        self.0
    }

    /// Host time now.
    pub fn now() -> Self {
        Self::from_us(avp_protocol::host_time::now_us())
    }
}

impl Add for Seconds {
    type Output = Seconds;
    fn add(self, rhs: Seconds) -> Seconds {
        Seconds(self.0 + rhs.0)
    }
}

impl Sub for Seconds {
    type Output = Seconds;
    fn sub(self, rhs: Seconds) -> Seconds {
        Seconds(self.0 - rhs.0)
    }
}

/// An end-effector pose with its closure in the robot base frame: the one `Pose` of the
/// workspace (`avp_protocol::layout`), shared with the bench.
pub use avp_protocol::layout::Pose;

/// Linear and angular rates in the base frame (velocity: m/s, rad/s; acceleration: m/s², rad/s²).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Twist {
    /// Linear part.
    pub linear: Vector3<f64>,
    /// Angular part, base frame.
    pub angular: Vector3<f64>,
}

/// One smoothed setpoint for the NUC.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// Host time the setpoint is for.
    pub t: Seconds,
    /// Commanded end-effector pose and closure (0 open … 1 closed), base frame.
    pub pose: Pose,
    /// Its velocity.
    pub velocity: Twist,
    /// Its acceleration.
    pub acceleration: Twist,
    /// Closure rate, 1/s.
    pub gripper_velocity: f64,
    /// Closure acceleration, 1/s².
    pub gripper_acceleration: f64,
    /// What the smoother was doing when it produced this setpoint.
    pub mode: MotionMode,
}

/// An action with the host time it is meant for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedAction {
    /// When the action should be reached.
    pub t: Seconds,
    /// The 10-D action: position (m), 6-D rotation, closure.
    pub action: Action,
}

/// A policy chunk, stamped. Only the first [`SmootherConfig::executed_actions`] are executed;
/// one more, if present, shapes the velocity at the last executed one.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TimedActions {
    /// In time order, strictly increasing.
    pub actions: Vec<TimedAction>,
}

impl TimedActions {
    /// Actions evenly spaced by `dt` from `t0` (the policy's 10 Hz layout).
    pub fn uniform(t0: Seconds, dt: Seconds, actions: &[Action]) -> Self {
        let actions = actions
            .iter()
            .enumerate()
            .map(|(k, &action)| TimedAction {
                t: Seconds(t0.0 + k as f64 * dt.0),
                action,
            })
            .collect();
        Self { actions }
    }
}
