//! The Franka Emika Panda's Cartesian limits (Franka's "Robot and interface specifications",
//! Euclidean norms), their one definition: the host's smoother validates its limits against
//! them (`avp_host::motion::PANDA_MAX`), the bench's simulated arm is clipped to them
//! (`avp_hil::sim::robot::Limits::PANDA`), and the NUC refuses a setpoint whose step exceeds them
//! ([`crate::nuc_link::PANDA_MAX_LINEAR_VELOCITY`] …, and `nuc/avp_nuc_codec.py`, which a test
//! holds equal to these).

/// Translational velocity (m/s).
pub const MAX_LINEAR_VELOCITY: f64 = 1.7;
/// Translational acceleration (m/s²).
pub const MAX_LINEAR_ACCELERATION: f64 = 13.0;
/// Translational jerk (m/s³).
pub const MAX_LINEAR_JERK: f64 = 6500.0;
/// Rotational velocity (rad/s).
pub const MAX_ANGULAR_VELOCITY: f64 = 2.5;
/// Rotational acceleration (rad/s²).
pub const MAX_ANGULAR_ACCELERATION: f64 = 25.0;
/// Rotational jerk (rad/s³).
pub const MAX_ANGULAR_JERK: f64 = 12_500.0;
/// Closure rate of the Franka Hand (1/s): about 0.1 m/s over its 8 cm stroke.
pub const MAX_CLOSURE_RATE: f64 = 1.25;
/// Closure acceleration (1/s²), derived like the rate.
pub const MAX_CLOSURE_ACCELERATION: f64 = 12.5;
/// Closure jerk (1/s³).
pub const MAX_CLOSURE_JERK: f64 = 1250.0;
