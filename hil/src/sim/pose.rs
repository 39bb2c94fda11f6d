//! The bench's pose with closure, in the 10-D state/action layout (the root ARCHITECTURE.md,
//! "Contracts"), whose one definition is `avp_protocol::layout`: end-effector position (3, m),
//! rotation as the first two columns of the rotation matrix (6), closure in [0, 1].

use nalgebra::{UnitQuaternion, Vector3};

/// Width of a state or action vector.
pub const POSE_DIM: usize = avp_protocol::layout::STATE_DIM;

/// An end-effector pose with a closure: what a state holds and what an action commands; the
/// workspace's one `Pose` (`avp_protocol::layout`), the host's too.
pub use avp_protocol::layout::Pose;

/// Rotation from its first two columns (Gram–Schmidt, `avp_protocol::layout`); the simulated
/// world takes degenerate columns as the identity where the host's safety layer refuses them.
pub fn six_d_to_rotation(a: Vector3<f64>, b: Vector3<f64>) -> UnitQuaternion<f64> {
    avp_protocol::layout::six_d_to_rotation(a, b).unwrap_or_else(|_| UnitQuaternion::identity())
}

/// The gripper pointing straight down (tool z = −base z), fingers along base y.
pub fn tool_down() -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
        let p = Pose::new(Vector3::new(0.5, -0.1, 0.3), q, 0.7);
        let back = Pose::from_vec10(&p.to_vec10());
        assert!((back.position - p.position).norm() < 1e-6);
        assert!(back.orientation.angle_to(&q) < 1e-5);
        assert!((back.closure - 0.7).abs() < 1e-6);
        let bad = Pose::from_vec10(&[0.0; 10]);
        assert_eq!(bad.orientation, UnitQuaternion::identity());
        assert_eq!(
            six_d_to_rotation(Vector3::x(), Vector3::x()),
            UnitQuaternion::identity()
        );
    }
}
