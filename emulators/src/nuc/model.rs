//! What the emulated NUC drives: a [`RobotModel`], and a first-order tracking model of its
//! own ([`FirstOrderRobot`]) for tests that need no simulated world
//! (`avp_hil::loops::realtime::WorldArm` drives that one).

use avp_protocol::nuc_link::{ErrorFlags, Setpoint};
use nalgebra::{UnitQuaternion, Vector3};

/// A commanded end-effector pose (robot base frame) with feed-forward rates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandedPose {
    /// Position, m.
    pub position: Vector3<f64>,
    /// Orientation.
    pub orientation: UnitQuaternion<f64>,
    /// Linear velocity, m/s.
    pub linear_velocity: Vector3<f64>,
    /// Angular velocity in the base frame, rad/s.
    pub angular_velocity: Vector3<f64>,
    /// Closure, 0 open … 1 closed.
    pub gripper: f64,
}

impl CommandedPose {
    /// The same pose with zero rates: what holding commands.
    pub fn still(&self) -> Self {
        Self {
            linear_velocity: Vector3::zeros(),
            angular_velocity: Vector3::zeros(),
            ..*self
        }
    }
}

/// What the model reports, as a real arm's state would.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelState {
    /// Measured end-effector position, m.
    pub position: Vector3<f64>,
    /// Measured orientation.
    pub orientation: UnitQuaternion<f64>,
    /// Joint positions, rad.
    pub joint_positions: [f64; 7],
    /// Measured closure.
    pub gripper: f64,
    /// Faults the arm reports (reflexes, limits).
    pub errors: ErrorFlags,
}

/// A robot the emulated NUC can drive: commanded by setpoints, stepped in time.
pub trait RobotModel: Send + 'static {
    /// The new setpoint to track (already validated by the NUC).
    fn command(&mut self, target: &CommandedPose);
    /// Advances the model by `dt` seconds.
    fn step(&mut self, dt: f64);
    /// The current measured state.
    fn state(&self) -> ModelState;
    /// Clears recoverable faults (Franka `recover()`); the default has none to clear.
    fn recover(&mut self) {}
    /// Sees each setpoint the NUC applies, exactly as it came off the wire, just before its
    /// [`RobotModel::command`] (for benches that check the stream); the default ignores it.
    fn observe_setpoint(&mut self, _setpoint: &Setpoint) {}
}

/// First-order tracking: the pose follows the setpoint with time constant `tau` plus the
/// setpoint's velocity as feed-forward (an impedance controller at steady state); the gripper
/// moves at a bounded rate. Joint positions are a fixed, plausible Panda posture.
#[derive(Debug, Clone)]
pub struct FirstOrderRobot {
    /// Tracking time constant, s.
    pub tau: f64,
    /// Gripper closure rate, 1/s.
    pub gripper_rate: f64,
    position: Vector3<f64>,
    orientation: UnitQuaternion<f64>,
    gripper: f64,
    target: CommandedPose,
    errors: ErrorFlags,
}

/// The Panda's "ready" posture, rad.
pub const READY_Q: [f64; 7] = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785];

impl FirstOrderRobot {
    /// At rest at `position`/`orientation` with closure `gripper`; τ = 20 ms, 1.25 closures/s.
    pub fn new(position: Vector3<f64>, orientation: UnitQuaternion<f64>, gripper: f64) -> Self {
        let target = CommandedPose {
            position,
            orientation,
            linear_velocity: Vector3::zeros(),
            angular_velocity: Vector3::zeros(),
            gripper,
        };
        Self {
            tau: 0.02,
            gripper_rate: 1.25,
            position,
            orientation,
            gripper,
            target,
            errors: ErrorFlags::NONE,
        }
    }

    /// Injects a fault (as a Franka reflex would), cleared by [`RobotModel::recover`].
    pub fn inject_fault(&mut self, errors: ErrorFlags) {
        self.errors |= errors;
    }

    /// The setpoint being tracked.
    pub fn target(&self) -> &CommandedPose {
        &self.target
    }
}

impl RobotModel for FirstOrderRobot {
    fn command(&mut self, target: &CommandedPose) {
        self.target = *target;
    }

    fn step(&mut self, dt: f64) {
        if !self.errors.is_empty() {
            // A reflex stops the arm where it is.
            return;
        }
        let k = (dt / self.tau).min(1.0);
        let t = &self.target;
        self.position += (t.position - self.position) * k + t.linear_velocity * dt;
        let err = (t.orientation * self.orientation.inverse()).scaled_axis();
        self.orientation =
            UnitQuaternion::from_scaled_axis(err * k + t.angular_velocity * dt) * self.orientation;
        let step = self.gripper_rate * dt;
        self.gripper += (t.gripper - self.gripper).clamp(-step, step);
    }

    fn state(&self) -> ModelState {
        ModelState {
            position: self.position,
            orientation: self.orientation,
            joint_positions: READY_Q,
            gripper: self.gripper,
            errors: self.errors,
        }
    }

    fn recover(&mut self) {
        self.errors = ErrorFlags::NONE;
        self.target = CommandedPose {
            position: self.position,
            orientation: self.orientation,
            linear_velocity: Vector3::zeros(),
            angular_velocity: Vector3::zeros(),
            gripper: self.gripper,
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_order_robot_converges() {
        let mut r =
            FirstOrderRobot::new(Vector3::new(0.5, 0.0, 0.3), UnitQuaternion::identity(), 0.0);
        let target = CommandedPose {
            position: Vector3::new(0.55, 0.0, 0.3),
            orientation: UnitQuaternion::from_euler_angles(0.0, 0.0, 0.3),
            linear_velocity: Vector3::zeros(),
            angular_velocity: Vector3::zeros(),
            gripper: 1.0,
        };
        r.command(&target);
        for _ in 0..1000 {
            r.step(1e-3);
        }
        let s = r.state();
        assert!((s.position - target.position).norm() < 1e-6);
        assert!(s.orientation.angle_to(&target.orientation) < 1e-6);
        assert!((s.gripper - 1.0).abs() < 1e-9);
        r.inject_fault(ErrorFlags::REFLEX);
        assert_eq!(r.state().errors, ErrorFlags::REFLEX);
        r.recover();
        assert!(r.state().errors.is_empty());
    }
}
