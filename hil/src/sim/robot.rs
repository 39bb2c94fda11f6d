//! The simulated Panda end effector: follows commanded setpoints through a critically damped
//! second-order tracking model clipped to the Panda's Cartesian limits (`avp_protocol::panda`), optionally held by a
//! contact (the cabinet handle), and reports a noisy measured state.

use nalgebra::{UnitQuaternion, Vector3};

use crate::sim::pose::Pose;
use crate::sim::rng::SimRng;

/// Cartesian limits of the Franka Emika Panda (datasheet values) and the tracking bandwidth.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Translational velocity (m/s).
    pub v_max: f64,
    /// Translational acceleration (m/s²).
    pub a_max: f64,
    /// Rotational velocity (rad/s).
    pub w_max: f64,
    /// Rotational acceleration (rad/s²).
    pub alpha_max: f64,
    /// Closure rate of the gripper or hand (1/s).
    pub closure_rate: f64,
    /// Natural frequency of the tracking loop (rad/s).
    pub omega: f64,
}

impl Limits {
    /// The Panda (`avp_protocol::panda`): 1.7 m/s, 13 m/s², 2.5 rad/s, 25 rad/s²; gripper 1.25
    /// closures per second.
    pub const PANDA: Limits = Limits {
        v_max: avp_protocol::panda::MAX_LINEAR_VELOCITY,
        a_max: avp_protocol::panda::MAX_LINEAR_ACCELERATION,
        w_max: avp_protocol::panda::MAX_ANGULAR_VELOCITY,
        alpha_max: avp_protocol::panda::MAX_ANGULAR_ACCELERATION,
        closure_rate: avp_protocol::panda::MAX_CLOSURE_RATE,
        omega: 14.0,
    };
}

/// Measurement noise of the reported state (standard deviations).
#[derive(Debug, Clone, Copy)]
pub struct StateNoise {
    /// Position (m).
    pub position: f64,
    /// Orientation, as a rotation vector per axis (rad).
    pub rotation: f64,
    /// Closure.
    pub closure: f64,
}

impl StateNoise {
    /// Joint-encoder-level noise propagated to the flange: 0.2 mm, 1 mrad, 0.5 % closure.
    pub const PANDA: StateNoise = StateNoise {
        position: 2e-4,
        rotation: 1e-3,
        closure: 5e-3,
    };
}

/// The end effector.
#[derive(Debug, Clone)]
pub struct Robot {
    limits: Limits,
    noise: StateNoise,
    /// Where the arm's own controller is (the impedance equilibrium).
    position: Vector3<f64>,
    velocity: Vector3<f64>,
    rotation: UnitQuaternion<f64>,
    angular_velocity: Vector3<f64>,
    closure: f64,
    target: Pose,
    /// When something holds the end effector (a grasped handle), where it actually is.
    held_at: Option<Vector3<f64>>,
    /// The newest measurement handed out (the true start pose before the first).
    last_measured: Pose,
    rng: SimRng,
}

impl Robot {
    /// A robot at rest at `start`, with measurement noise drawn from `rng`.
    pub fn new(start: Pose, rng: SimRng) -> Self {
        Self {
            limits: Limits::PANDA,
            noise: StateNoise::PANDA,
            position: start.position,
            velocity: Vector3::zeros(),
            rotation: start.orientation,
            angular_velocity: Vector3::zeros(),
            closure: start.closure,
            target: start,
            held_at: None,
            last_measured: start,
            rng,
        }
    }

    /// The setpoint to track (clamped closure; non-finite setpoints are ignored).
    pub fn set_target(&mut self, target: Pose) {
        let finite = target.position.iter().all(|v| v.is_finite())
            && target.orientation.coords.iter().all(|v| v.is_finite())
            && target.closure.is_finite();
        if finite {
            self.target = Pose {
                closure: target.closure.clamp(0.0, 1.0),
                ..target
            };
        }
    }

    /// The current setpoint.
    pub fn target(&self) -> Pose {
        self.target
    }

    /// Advances the tracking model by `dt` seconds.
    pub fn tick(&mut self, dt: f64) {
        let l = self.limits;
        let (kp, kd) = (l.omega * l.omega, 2.0 * l.omega);
        let acc = clamp_norm(
            kp * (self.target.position - self.position) - kd * self.velocity,
            l.a_max,
        );
        self.velocity = clamp_norm(self.velocity + acc * dt, l.v_max);
        self.position += self.velocity * dt;

        let err = (self.target.orientation * self.rotation.inverse()).scaled_axis();
        let alpha = clamp_norm(kp * err - kd * self.angular_velocity, l.alpha_max);
        self.angular_velocity = clamp_norm(self.angular_velocity + alpha * dt, l.w_max);
        self.rotation =
            UnitQuaternion::from_scaled_axis(self.angular_velocity * dt) * self.rotation;

        let step = l.closure_rate * dt;
        self.closure += (self.target.closure - self.closure).clamp(-step, step);
    }

    /// Where the arm's controller is (the impedance equilibrium when held).
    pub fn reference_position(&self) -> Vector3<f64> {
        self.position
    }

    /// Translational velocity of the reference (m/s).
    pub fn velocity(&self) -> Vector3<f64> {
        self.velocity
    }

    /// Holds the end effector at `p` (or releases it with `None`).
    pub fn hold(&mut self, p: Option<Vector3<f64>>) {
        self.held_at = p;
    }

    /// The true pose of the end effector.
    pub fn pose(&self) -> Pose {
        Pose::new(
            self.held_at.unwrap_or(self.position),
            self.rotation,
            self.closure,
        )
    }

    /// The pose as the robot reports it: the true pose plus measurement noise.
    pub fn measured(&mut self) -> Pose {
        let n = self.noise;
        let p = self.pose();
        let r = &mut self.rng;
        let dp = Vector3::new(r.normal(), r.normal(), r.normal()) * n.position;
        let dr = Vector3::new(r.normal(), r.normal(), r.normal()) * n.rotation;
        let closure = (p.closure + r.normal() * n.closure).clamp(0.0, 1.0);
        self.last_measured = Pose::new(
            p.position + dp,
            UnitQuaternion::from_scaled_axis(dr) * p.orientation,
            closure,
        );
        self.last_measured
    }

    /// The newest measurement [`Robot::measured`] handed out, without drawing noise: what an
    /// observer that must not change the episode (a trace) reads.
    pub fn last_measured(&self) -> Pose {
        self.last_measured
    }
}

fn clamp_norm(v: Vector3<f64>, max: f64) -> Vector3<f64> {
    let n = v.norm();
    if n > max {
        v * (max / n)
    } else {
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::pose::tool_down;

    #[test]
    fn tracks_within_limits() {
        let start = Pose::new(Vector3::new(0.4, 0.0, 0.3), tool_down(), 0.0);
        let mut r = Robot::new(start, SimRng::new(1));
        r.set_target(Pose::new(Vector3::new(0.6, 0.1, 0.2), tool_down(), 1.0));
        let mut vmax: f64 = 0.0;
        for _ in 0..2000 {
            r.tick(1e-3);
            vmax = vmax.max(r.velocity().norm());
        }
        assert!(vmax <= Limits::PANDA.v_max + 1e-9);
        assert!((r.pose().position - Vector3::new(0.6, 0.1, 0.2)).norm() < 1e-3);
        assert!((r.pose().closure - 1.0).abs() < 1e-9);
        let m = r.measured();
        assert!((m.position - r.pose().position).norm() < 5e-3);
    }
}
