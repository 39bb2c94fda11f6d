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

    /// The bench's own rule on top of the shared conversion (whose round trip
    /// `avp_protocol::layout` tests): degenerate columns read as the identity.
    #[test]
    fn degenerate_columns_read_as_the_identity() {
        assert_eq!(
            six_d_to_rotation(Vector3::x(), Vector3::x()),
            UnitQuaternion::identity()
        );
        assert_eq!(
            Pose::from_vec10(&[0.0; POSE_DIM]).orientation,
            UnitQuaternion::identity()
        );
    }
}
