//! The 10-D state/action layout (the root ARCHITECTURE.md, "Contracts"), its one definition:
//! end-effector position (3, m, robot base frame), rotation as the first two columns of its
//! rotation matrix (6, column-major), closure of the gripper or hand in [0, 1] (1).
//!
//! States and actions in datasets, in the policy's input and output and in the host's safety
//! layer are all this vector. The widths and index ranges are plain constants (no_std); with the
//! `pose` feature the 6-D rotation conversion ([`six_d_to_rotation`], [`rotation_to_six_d`]) and
//! the vector of a pose ([`vec10`]) come too, on nalgebra without std.

use core::ops::Range;

/// Values of the position part (x, y, z; m).
pub const POSITION_DIM: usize = 3;
/// Values of the rotation part: the rotation matrix's first two columns.
pub const ROTATION_DIM: usize = 6;
/// Values of the closure part.
pub const CLOSURE_DIM: usize = 1;
/// Width of a state or action vector.
pub const STATE_DIM: usize = POSITION_DIM + ROTATION_DIM + CLOSURE_DIM;

/// Where the position lies in a state or action vector.
pub const POSITION: Range<usize> = 0..POSITION_DIM;
/// Where the 6-D rotation lies: column 1 of the matrix, then column 2.
pub const ROTATION: Range<usize> = POSITION_DIM..POSITION_DIM + ROTATION_DIM;
/// Index of the closure.
pub const CLOSURE: usize = POSITION_DIM + ROTATION_DIM;

const _: () = assert!(STATE_DIM == 10 && CLOSURE == STATE_DIM - 1);

#[cfg(feature = "pose")]
pub use rotation::{rotation_to_six_d, six_d_to_rotation, split_vec10, vec10, Pose, SixDError};

#[cfg(feature = "pose")]
mod rotation {
    use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

    use super::{CLOSURE, POSITION, ROTATION, STATE_DIM};

    /// Why a 6-D rotation has no rotation matrix.
    #[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
    pub enum SixDError {
        /// A component is NaN or infinite.
        #[error("6-D rotation has a non-finite component")]
        NonFinite,
        /// A column is (nearly) zero.
        #[error("6-D rotation column {column} has norm {norm:.3e}")]
        ZeroColumn {
            /// 1 or 2.
            column: u8,
            /// Its Euclidean norm.
            norm: f64,
        },
        /// The two columns are (nearly) parallel: `sine` is the sine of the angle between them.
        #[error("6-D rotation columns are nearly parallel (sin = {sine:.3e})")]
        Parallel {
            /// Sine of the angle between the columns.
            sine: f64,
        },
    }

    /// Rotation from the first two columns of its matrix, by Gram–Schmidt (Zhou et al. 2019):
    /// `c1 = a/|a|`, `c2 = (b − (c1·b) c1)/|…|`, `c3 = c1 × c2`.
    ///
    /// Policy outputs are only approximately orthonormal, so this keeps `a`'s direction and
    /// fixes the rest. Columns shorter than `1e-6` or within `1e-6` rad of parallel are an error
    /// rather than an arbitrary rotation: a degenerate action must be refused, not executed.
    pub fn six_d_to_rotation(
        a: Vector3<f64>,
        b: Vector3<f64>,
    ) -> Result<UnitQuaternion<f64>, SixDError> {
        if !a.iter().chain(b.iter()).all(|v| v.is_finite()) {
            return Err(SixDError::NonFinite);
        }
        let (na, nb) = (a.norm(), b.norm());
        if na < 1e-6 {
            return Err(SixDError::ZeroColumn {
                column: 1,
                norm: na,
            });
        }
        if nb < 1e-6 {
            return Err(SixDError::ZeroColumn {
                column: 2,
                norm: nb,
            });
        }
        let c1 = a / na;
        let ortho = b - c1 * c1.dot(&b);
        let sine = ortho.norm() / nb;
        if sine < 1e-6 {
            return Err(SixDError::Parallel { sine });
        }
        let c2 = ortho / ortho.norm();
        let c3 = c1.cross(&c2);
        let m = Matrix3::from_columns(&[c1, c2, c3]);
        Ok(UnitQuaternion::from_rotation_matrix(
            &Rotation3::from_matrix_unchecked(m),
        ))
    }

    /// The 6-D representation of a rotation: its matrix's first two columns, column-major.
    pub fn rotation_to_six_d(q: &UnitQuaternion<f64>) -> [f64; 6] {
        let m = q.to_rotation_matrix();
        let m = m.matrix();
        [
            m[(0, 0)],
            m[(1, 0)],
            m[(2, 0)],
            m[(0, 1)],
            m[(1, 1)],
            m[(2, 1)],
        ]
    }

    /// The 10-D vector (f32, as stored and as the policy sees it) of a pose and closure.
    pub fn vec10(
        position: &Vector3<f64>,
        orientation: &UnitQuaternion<f64>,
        closure: f64,
    ) -> [f32; STATE_DIM] {
        let mut v = [0.0f32; STATE_DIM];
        for (o, p) in v[POSITION].iter_mut().zip(position.iter()) {
            *o = *p as f32;
        }
        for (o, r) in v[ROTATION].iter_mut().zip(rotation_to_six_d(orientation)) {
            *o = r as f32;
        }
        v[CLOSURE] = closure as f32;
        v
    }

    /// An end-effector pose with its closure, the typed form of the 10-D vector: what a state
    /// holds, what an action or a setpoint commands, on the host and the bench alike.
    #[derive(Debug, Clone, Copy, PartialEq)]
    pub struct Pose {
        /// Position of the end effector, m, robot base frame.
        pub position: Vector3<f64>,
        /// Orientation of the end effector relative to the base frame.
        pub orientation: UnitQuaternion<f64>,
        /// Gripper or hand closure, 0 open … 1 closed.
        pub closure: f64,
    }

    impl Pose {
        /// A pose from its parts.
        pub fn new(position: Vector3<f64>, orientation: UnitQuaternion<f64>, closure: f64) -> Self {
            Self {
                position,
                orientation,
                closure,
            }
        }

        /// Every component finite.
        pub fn is_finite(&self) -> bool {
            self.position
                .iter()
                .chain(self.orientation.coords.iter())
                .all(|v| v.is_finite())
                && self.closure.is_finite()
        }

        /// The 10-D vector (f32, as stored).
        pub fn to_vec10(&self) -> [f32; STATE_DIM] {
            vec10(&self.position, &self.orientation, self.closure)
        }

        /// Reads a 10-D vector leniently, as the simulated world takes a command: the rotation
        /// columns are orthonormalised ([`six_d_to_rotation`]), degenerate ones give the identity
        /// and the closure is clamped to [0, 1]. (The host's safety layer refuses such vectors
        /// instead of reading them.)
        pub fn from_vec10(v: &[f32; STATE_DIM]) -> Self {
            let (position, a, b, closure) = split_vec10(v);
            Self {
                position,
                orientation: six_d_to_rotation(a, b).unwrap_or_else(|_| UnitQuaternion::identity()),
                closure: closure.clamp(0.0, 1.0),
            }
        }
    }

    /// The parts of a 10-D vector in f64, as stored (nothing checked or orthonormalised):
    /// position, the rotation's two columns, closure.
    pub fn split_vec10(v: &[f32; STATE_DIM]) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>, f64) {
        let f = |i: usize| f64::from(v[i]);
        let (p, r) = (POSITION.start, ROTATION.start);
        (
            Vector3::new(f(p), f(p + 1), f(p + 2)),
            Vector3::new(f(r), f(r + 1), f(r + 2)),
            Vector3::new(f(r + 3), f(r + 4), f(r + 5)),
            f(CLOSURE),
        )
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn six_d_round_trip_and_orthonormalises() {
            let q = UnitQuaternion::from_euler_angles(0.3, -1.2, 2.9);
            let v = rotation_to_six_d(&q);
            let back = six_d_to_rotation(
                Vector3::new(v[0], v[1], v[2]) * 3.0,
                Vector3::new(v[3], v[4], v[5]) + Vector3::new(v[0], v[1], v[2]) * 0.2,
            )
            .unwrap();
            assert!(back.angle_to(&q) < 1e-12);
        }

        #[test]
        fn degenerate_six_d_is_an_error() {
            let x = Vector3::x();
            assert!(matches!(
                six_d_to_rotation(x, x * 2.0),
                Err(SixDError::Parallel { .. })
            ));
            assert!(matches!(
                six_d_to_rotation(Vector3::zeros(), x),
                Err(SixDError::ZeroColumn { column: 1, .. })
            ));
            assert_eq!(
                six_d_to_rotation(Vector3::new(f64::NAN, 0.0, 0.0), x),
                Err(SixDError::NonFinite)
            );
        }

        #[test]
        fn vec10_is_position_columns_closure() {
            // A quarter turn about z: column 1 is +y, column 2 is −x.
            let q =
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), core::f64::consts::FRAC_PI_2);
            let v = vec10(&Vector3::new(0.5, -0.25, 0.125), &q, 0.75);
            let want = [0.5, -0.25, 0.125, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.75];
            for (got, want) in v.iter().zip(want) {
                assert!((got - want).abs() < 1e-7, "{v:?}");
            }
            let (p, c1, c2, closure) = split_vec10(&v);
            assert_eq!(p, Vector3::new(0.5, -0.25, 0.125));
            assert!((c1 - Vector3::y()).norm() < 1e-7 && (c2 + Vector3::x()).norm() < 1e-7);
            assert_eq!(closure, 0.75);
            let back = six_d_to_rotation(c1, c2).unwrap();
            assert!(back.angle_to(&q) < 1e-6);
        }

        #[test]
        fn pose_round_trip_and_lenient_reading() {
            let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
            let p = Pose::new(Vector3::new(0.5, -0.1, 0.3), q, 0.7);
            let back = Pose::from_vec10(&p.to_vec10());
            assert!((back.position - p.position).norm() < 1e-6);
            assert!(back.orientation.angle_to(&q) < 1e-5);
            assert!((back.closure - 0.7).abs() < 1e-6);
            let bad = Pose::from_vec10(&[0.0; STATE_DIM]);
            assert_eq!(bad.orientation, UnitQuaternion::identity());
            let mut over = p.to_vec10();
            over[CLOSURE] = 1.5;
            assert_eq!(Pose::from_vec10(&over).closure, 1.0);
            assert!(
                p.is_finite()
                    && !Pose {
                        closure: f64::NAN,
                        ..p
                    }
                    .is_finite()
            );
        }
    }
}
