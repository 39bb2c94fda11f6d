//! Rotations for the smoother: the 6-D action representation (re-exported from
//! `avp_protocol::layout`, its one definition), SO(3) logarithm with a direction hint at ±π, and the left Jacobian that maps rotation-vector rates to angular
//! velocity.
//!
//! Convention: a rotation vector `φ` perturbs a reference `R_a` in the **base frame**,
//! `R = exp(φ) · R_a`. Then the base-frame angular velocity is `ω = J_l(φ) · φ̇`, with `J_l` the
//! left Jacobian of SO(3). Perturbing in the base frame (not the tool frame) keeps the axes of
//! the per-axis limits fixed in the base frame while the reference moves.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// Below this angle (rad) the Jacobians use their Taylor series.
const SMALL_ANGLE: f64 = 1e-4;

// The 6-D representation is the 10-D layout's; its one definition is the protocol's.
pub use avp_protocol::layout::{rotation_to_six_d, six_d_to_rotation, SixDError};

/// `exp(φ)`: the rotation by `|φ|` about `φ/|φ|`.
pub fn exp(phi: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*phi)
}

/// `log(q)` with angle in `[0, π]`; at (nearly) `π`, of the two opposite vectors that give the
/// same rotation, the one closer to `hint`.
///
/// Exactly at π `log` has no unique answer, and a smoother that re-anchors every cycle would
/// see the chosen axis flip sign between cycles and dither. The hint (the previous target's
/// vector, or the current angular velocity) makes the choice sticky: the motion keeps turning
/// the way it started. Beyond π by up to `WRAP_BAND` the hinted vector is kept (angle
/// slightly over π), which is the same rotation reached the way the arm is already going.
pub fn log_hinted(q: &UnitQuaternion<f64>, hint: &Vector3<f64>) -> Vector3<f64> {
    /// Half-width (rad) of the band around π where the hint decides.
    const WRAP_BAND: f64 = 0.05;
    let phi = q.scaled_axis();
    let angle = phi.norm();
    if angle < std::f64::consts::PI - WRAP_BAND || phi.dot(hint) >= 0.0 {
        return phi;
    }
    // The same rotation the other way round: angle 2π − |φ| about −φ̂.
    phi - phi * (2.0 * std::f64::consts::PI / angle)
}

/// Skew-symmetric matrix `[v]×` with `[v]× w = v × w`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Left Jacobian of SO(3): `ω = J_l(φ) φ̇` for `R = exp(φ) R_a`.
///
/// `J_l = I + (1 − cos θ)/θ² [φ]× + (θ − sin θ)/θ³ [φ]×²`.
pub fn left_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = phi.norm_squared();
    let theta = theta2.sqrt();
    let (b, c) = if theta < SMALL_ANGLE {
        (0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0)
    } else {
        (
            (1.0 - theta.cos()) / theta2,
            (theta - theta.sin()) / (theta2 * theta),
        )
    };
    let k = skew(phi);
    Matrix3::identity() + k * b + k * k * c
}

/// Inverse left Jacobian: `φ̇ = J_l⁻¹(φ) ω`. Finite for `|φ| < 2π`.
///
/// `J_l⁻¹ = I − ½[φ]× + (1/θ² − cot(θ/2)/(2θ)) [φ]×²`.
pub fn left_jacobian_inverse(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = phi.norm_squared();
    let theta = theta2.sqrt();
    let c = if theta < SMALL_ANGLE {
        1.0 / 12.0 + theta2 / 720.0
    } else {
        // cot(θ/2) written as sin θ / (1 − cos θ): no division by tan(π/2) at θ = π.
        1.0 / theta2 - theta.sin() / (1.0 - theta.cos()) / (2.0 * theta)
    };
    let k = skew(phi);
    Matrix3::identity() - k * 0.5 + k * k * c
}

/// Base-frame angular velocity that turns `from` into `to` in `dt` seconds at a constant rate:
/// `log(to · from⁻¹) / dt`.
pub fn angular_rate(from: &UnitQuaternion<f64>, to: &UnitQuaternion<f64>, dt: f64) -> Vector3<f64> {
    (to * from.inverse()).scaled_axis() / dt
}

/// Tilt (rad, 0 … π) of the tool from vertical: the angle between the tool's z axis and
/// straight down (the base frame's −z). 0 is the Panda's hand pointing down, as it holds a cup
/// upright; a pour turns it up towards π/2.
pub fn tilt_from_vertical(q: &UnitQuaternion<f64>) -> f64 {
    (-(q * Vector3::z()).z).clamp(-1.0, 1.0).acos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn close(a: &Matrix3<f64>, b: &Matrix3<f64>, tol: f64) -> bool {
        (a - b).abs().max() < tol
    }

    #[test]
    fn tilt_is_the_tool_axis_from_straight_down() {
        let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI);
        assert!(tilt_from_vertical(&down).abs() < 1e-9);
        let turned = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.7) * down;
        assert!((tilt_from_vertical(&turned) - 0.7).abs() < 1e-9);
        // Turning about the vertical changes nothing.
        let spun = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 1.3) * turned;
        assert!((tilt_from_vertical(&spun) - 0.7).abs() < 1e-9);
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        for phi in [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(1e-6, -2e-6, 0.0),
            Vector3::new(0.4, -0.2, 1.0),
            Vector3::new(0.0, 3.1, 0.0),
        ] {
            let rate = Vector3::new(0.3, -0.7, 0.2);
            let h = 1e-6;
            let r1 = exp(&(phi + rate * h));
            let r0 = exp(&(phi - rate * h));
            let omega = (r1 * r0.inverse()).scaled_axis() / (2.0 * h);
            let predicted = left_jacobian(&phi) * rate;
            assert!((omega - predicted).norm() < 1e-6, "{phi:?}");
            let inv = left_jacobian_inverse(&phi);
            assert!(close(
                &(inv * left_jacobian(&phi)),
                &Matrix3::identity(),
                1e-9
            ));
        }
    }

    #[test]
    fn inverse_jacobian_is_finite_at_pi() {
        let phi = Vector3::new(0.0, 0.0, PI);
        let inv = left_jacobian_inverse(&phi);
        assert!(inv.iter().all(|v| v.is_finite()));
        assert!(close(
            &(inv * left_jacobian(&phi)),
            &Matrix3::identity(),
            1e-9
        ));
    }

    #[test]
    fn log_hint_picks_the_side_at_pi() {
        let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), PI - 0.01);
        let plain = log_hinted(&q, &Vector3::z());
        assert!((plain - Vector3::z() * (PI - 0.01)).norm() < 1e-9);
        let other = log_hinted(&q, &-Vector3::z());
        assert!((other + Vector3::z() * (PI + 0.01)).norm() < 1e-9);
        assert!(exp(&other).angle_to(&q) < 1e-9);
        // Far from π the hint is ignored.
        let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 1.0);
        assert!((log_hinted(&q, &-Vector3::z()) - Vector3::z()).norm() < 1e-9);
    }
}
