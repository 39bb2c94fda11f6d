//! Kinematic limits of the smoothed setpoints, and what a limit implies for stopping.
//!
//! Limits are **per axis**: Ruckig bounds each degree of freedom on its own, so a
//! translational limit of 0.5 m/s bounds each of x, y, z and the speed along a diagonal can
//! reach √3 · 0.5 m/s. [`Limits::validate`] therefore checks √3 × every per-axis limit against
//! the Panda's (Euclidean) Cartesian limits, so a configuration that passes cannot ask the arm
//! for more than it can do in any direction.

/// Velocity, acceleration and jerk bounds of one axis (SI units of that axis).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisLimits {
    /// Per-axis speed bound (m/s, rad/s, or closures/s).
    pub velocity: f64,
    /// Per-axis acceleration bound (…/s²).
    pub acceleration: f64,
    /// Per-axis jerk bound (…/s³).
    pub jerk: f64,
}

impl AxisLimits {
    /// Bounds from their values.
    pub const fn new(velocity: f64, acceleration: f64, jerk: f64) -> Self {
        Self {
            velocity,
            acceleration,
            jerk,
        }
    }

    fn is_valid(&self) -> bool {
        [self.velocity, self.acceleration, self.jerk]
            .iter()
            .all(|v| v.is_finite() && *v > 0.0)
    }

    fn within(&self, max: &AxisLimits, factor: f64) -> bool {
        self.velocity * factor <= max.velocity
            && self.acceleration * factor <= max.acceleration
            && self.jerk * factor <= max.jerk
    }

    /// A conservative bound on the distance needed to stop from speed `v` (≥ 0) with zero
    /// initial acceleration under these limits.
    ///
    /// The jerk-limited stop covers `v²/(2a) + v·a/(2j)` when it reaches full deceleration and
    /// `v·√(v/j)` when it does not; the first expression bounds the second too (AM–GM), so it
    /// is used throughout.
    pub fn stopping_distance(&self, v: f64) -> f64 {
        let (a, j) = (self.acceleration, self.jerk);
        v * v / (2.0 * a) + v * a / (2.0 * j)
    }

    /// The largest speed from which [`Self::stopping_distance`] is at most `d` (≥ 0): the
    /// positive root of `v²/(2a) + v·a/(2j) = d`.
    pub fn speed_to_stop_within(&self, d: f64) -> f64 {
        let (a, j) = (self.acceleration, self.jerk);
        let k = a * a / j;
        0.5 * (-k + (k * k + 8.0 * a * d.max(0.0)).sqrt())
    }

    /// A conservative bound on how far from where it starts, either way, an axis moves while
    /// braking to rest from speed `v` (≥ 0) with acceleration `acc` of either sign.
    ///
    /// Ramping the acceleration out takes at most `|acc|/j` and changes the speed by at most
    /// `acc²/(2j)`. Along the motion that raises the speed; against a slow motion it reverses
    /// it, and the reverse stop then lies behind the start. Either way no speed exceeds
    /// `v_peak = v + acc²/(2j)`, so the ramp covers at most `v_peak·|acc|/j` and the stop after
    /// it at most the stop from `v_peak`.
    pub fn stopping_distance_from(&self, v: f64, acc: f64) -> f64 {
        let ramp = acc.abs() / self.jerk;
        let v_peak = v + acc * acc / (2.0 * self.jerk);
        v_peak * ramp + self.stopping_distance(v_peak)
    }
}

/// Limits of the three groups of degrees of freedom the smoother moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Each of x, y, z of the end effector (m/s, m/s², m/s³).
    pub translation: AxisLimits,
    /// Each base-frame component of the angular velocity (rad/s, rad/s², rad/s³).
    pub rotation: AxisLimits,
    /// Gripper or hand closure (1/s, 1/s², 1/s³).
    pub gripper: AxisLimits,
}

/// The Franka Emika Panda's Cartesian limits (datasheet, Euclidean norms) and a gripper bound
/// derived from the Franka Hand (about 0.1 m/s over an 8 cm stroke, so ~1.25 closures/s); the
/// numbers' one definition is `avp_protocol::panda`.
pub const PANDA_MAX: Limits = {
    use avp_protocol::panda as p;
    Limits {
        translation: AxisLimits::new(
            p::MAX_LINEAR_VELOCITY,
            p::MAX_LINEAR_ACCELERATION,
            p::MAX_LINEAR_JERK,
        ),
        rotation: AxisLimits::new(
            p::MAX_ANGULAR_VELOCITY,
            p::MAX_ANGULAR_ACCELERATION,
            p::MAX_ANGULAR_JERK,
        ),
        gripper: AxisLimits::new(
            p::MAX_CLOSURE_RATE,
            p::MAX_CLOSURE_ACCELERATION,
            p::MAX_CLOSURE_JERK,
        ),
    }
};

impl Default for Limits {
    /// Well inside the Panda: 0.5 m/s, 3 m/s², 1000 m/s³; 1 rad/s, 6 rad/s², 2000 rad/s³;
    /// the gripper at 1 closure/s, 10 /s², 1000 /s³.
    fn default() -> Self {
        Self {
            translation: AxisLimits::new(0.5, 3.0, 1000.0),
            rotation: AxisLimits::new(1.0, 6.0, 2000.0),
            gripper: AxisLimits::new(1.0, 10.0, 1000.0),
        }
    }
}

/// A limit configuration the smoother refuses.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum LimitsError {
    /// A bound is zero, negative or not finite.
    #[error("{group} limits must be finite and positive: {limits:?}")]
    Invalid {
        /// "translation", "rotation" or "gripper".
        group: &'static str,
        /// The offending bounds.
        limits: AxisLimits,
    },
    /// A bound, times √3 for the Cartesian groups, exceeds the Panda's.
    #[error("{group} limits {limits:?} exceed the Panda's {panda:?} (per-axis × √3 for Cartesian groups)")]
    AbovePanda {
        /// "translation", "rotation" or "gripper".
        group: &'static str,
        /// The offending bounds.
        limits: AxisLimits,
        /// The Panda's.
        panda: AxisLimits,
    },
}

impl Limits {
    /// Checks every bound is positive and finite and none exceeds [`PANDA_MAX`] (the per-axis
    /// Cartesian bounds multiplied by √3, the worst diagonal).
    pub fn validate(&self) -> Result<(), LimitsError> {
        let sqrt3 = 3f64.sqrt();
        let groups = [
            (
                "translation",
                self.translation,
                PANDA_MAX.translation,
                sqrt3,
            ),
            ("rotation", self.rotation, PANDA_MAX.rotation, sqrt3),
            ("gripper", self.gripper, PANDA_MAX.gripper, 1.0),
        ];
        for (group, limits, panda, factor) in groups {
            if !limits.is_valid() {
                return Err(LimitsError::Invalid { group, limits });
            }
            if !limits.within(&panda, factor) {
                return Err(LimitsError::AbovePanda {
                    group,
                    limits,
                    panda,
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_panda_times_root3_is_not() {
        Limits::default().validate().unwrap();
        let mut l = Limits::default();
        l.translation.velocity = 1.0; // √3 · 1.0 > 1.7
        assert!(matches!(
            l.validate(),
            Err(LimitsError::AbovePanda {
                group: "translation",
                ..
            })
        ));
        l.translation.velocity = f64::NAN;
        assert!(matches!(l.validate(), Err(LimitsError::Invalid { .. })));
    }

    #[test]
    fn panda_max_is_the_datasheet() {
        assert_eq!(PANDA_MAX.translation, AxisLimits::new(1.7, 13.0, 6500.0));
        assert_eq!(PANDA_MAX.rotation, AxisLimits::new(2.5, 25.0, 12_500.0));
        assert_eq!(PANDA_MAX.gripper, AxisLimits::new(1.25, 12.5, 1250.0));
    }

    #[test]
    fn stopping_speed_inverts_stopping_distance() {
        let l = Limits::default().translation;
        for d in [0.0, 1e-4, 0.01, 0.3] {
            let v = l.speed_to_stop_within(d);
            assert!((l.stopping_distance(v) - d).abs() < 1e-12, "{d}");
        }
        assert_eq!(l.stopping_distance_from(0.2, 0.0), l.stopping_distance(0.2));
        assert_eq!(
            l.stopping_distance_from(0.2, -1.0),
            l.stopping_distance_from(0.2, 1.0)
        );
    }
}
