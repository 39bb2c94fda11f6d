//! Helpers shared by the motion tests: poses, chunks, and a limit checker over consecutive
//! setpoints.
#![allow(dead_code)] // each test binary uses a subset

use avp_host::motion::{
    to_action, Action, Limits, Pose, Seconds, Setpoint, SmootherConfig, TimedActions,
};
use nalgebra::{UnitQuaternion, Vector3};

/// Tool pointing down, the usual table-top orientation.
pub fn down() -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
}

/// A pose in the middle of the default workspace.
pub fn home() -> Pose {
    Pose::new(Vector3::new(0.5, 0.0, 0.3), down())
}

/// An action at `p` with orientation `r` and closure `g`.
pub fn action(p: Vector3<f64>, r: UnitQuaternion<f64>, g: f64) -> Action {
    to_action(&Pose::new(p, r), g)
}

/// `n` actions every 100 ms from `t0`, produced by `f(k)`.
pub fn chunk(t0: f64, n: usize, f: impl Fn(usize) -> Action) -> TimedActions {
    let actions: Vec<Action> = (0..n).map(f).collect();
    TimedActions::uniform(Seconds(t0), Seconds(0.1), &actions)
}

/// Tolerances of the limit checks, relative to each limit plus an absolute floor. They absorb
/// floating-point rounding (translation, gripper) and, for rotation, the dropped `J̇_l φ̇`
/// term of the chart mapping (≈ ½|ω||ω̇|·dt on acceleration, ½|ω||ω̇| on jerk: 3e-3 rad/s² and
/// 3 rad/s³ at the default limits, i.e. < 0.2 % of the jerk limit).
pub const REL_TOL: f64 = 1e-6;
/// Absolute floors: (velocity, acceleration, jerk) for translation/gripper and for rotation.
pub const ABS_TOL_LINEAR: [f64; 3] = [1e-9, 1e-6, 1e-3];
pub const ABS_TOL_ROTATION: [f64; 3] = [1e-6, 1e-2, 5.0];

/// The worst ratio of a measured quantity to its limit (≤ 1 within tolerance is good).
#[derive(Debug, Clone, Copy, Default)]
pub struct Worst {
    pub velocity: f64,
    pub acceleration: f64,
    pub jerk: f64,
}

/// Checks one step from `a` to `b`: reported velocity and acceleration within limits, and the
/// finite differences of position, velocity and acceleration over the integrated time within
/// the velocity, acceleration and jerk limits, per axis. Returns a description of the first
/// violation.
pub fn check_step(
    a: &Setpoint,
    b: &Setpoint,
    config: &SmootherConfig,
    worst: &mut Worst,
) -> Result<(), String> {
    let elapsed = b.t.0 - a.t.0;
    if elapsed <= 0.0 {
        return Ok(());
    }
    let dt = elapsed.min(config.max_step.0);
    let l: &Limits = &config.limits;
    let lin = |name: &str, x: f64, lim: f64, abs: f64, w: &mut f64| -> Result<(), String> {
        *w = w.max(x.abs() / lim);
        if x.abs() <= lim * (1.0 + REL_TOL) + abs {
            Ok(())
        } else {
            Err(format!("{name} = {x} exceeds {lim} at t = {:.6}", b.t.0))
        }
    };
    for i in 0..3 {
        let t = &l.translation;
        lin(
            "v",
            b.velocity.linear[i],
            t.velocity,
            ABS_TOL_LINEAR[0],
            &mut worst.velocity,
        )?;
        lin(
            "a",
            b.acceleration.linear[i],
            t.acceleration,
            ABS_TOL_LINEAR[1],
            &mut worst.acceleration,
        )?;
        let dp = (b.pose.position[i] - a.pose.position[i]) / dt;
        lin(
            "Δp/dt",
            dp,
            t.velocity,
            ABS_TOL_LINEAR[0],
            &mut worst.velocity,
        )?;
        let dv = (b.velocity.linear[i] - a.velocity.linear[i]) / dt;
        lin(
            "Δv/dt",
            dv,
            t.acceleration,
            ABS_TOL_LINEAR[1],
            &mut worst.acceleration,
        )?;
        let da = (b.acceleration.linear[i] - a.acceleration.linear[i]) / dt;
        lin("Δa/dt", da, t.jerk, ABS_TOL_LINEAR[2], &mut worst.jerk)?;

        let r = &l.rotation;
        lin(
            "ω",
            b.velocity.angular[i],
            r.velocity,
            ABS_TOL_ROTATION[0],
            &mut worst.velocity,
        )?;
        lin(
            "ω̇",
            b.acceleration.angular[i],
            r.acceleration,
            ABS_TOL_ROTATION[1],
            &mut worst.acceleration,
        )?;
        let dphi = (b.pose.orientation * a.pose.orientation.inverse()).scaled_axis()[i] / dt;
        lin(
            "Δφ/dt",
            dphi,
            r.velocity,
            ABS_TOL_ROTATION[0],
            &mut worst.velocity,
        )?;
        let dw = (b.velocity.angular[i] - a.velocity.angular[i]) / dt;
        lin(
            "Δω/dt",
            dw,
            r.acceleration,
            ABS_TOL_ROTATION[1],
            &mut worst.acceleration,
        )?;
        let dal = (b.acceleration.angular[i] - a.acceleration.angular[i]) / dt;
        lin("Δω̇/dt", dal, r.jerk, ABS_TOL_ROTATION[2], &mut worst.jerk)?;
    }
    let g = &l.gripper;
    lin(
        "ġ",
        b.gripper_velocity,
        g.velocity,
        ABS_TOL_LINEAR[0],
        &mut worst.velocity,
    )?;
    lin(
        "g̈",
        b.gripper_acceleration,
        g.acceleration,
        ABS_TOL_LINEAR[1],
        &mut worst.acceleration,
    )?;
    lin(
        "Δg/dt",
        (b.gripper - a.gripper) / dt,
        g.velocity,
        ABS_TOL_LINEAR[0],
        &mut worst.velocity,
    )?;
    lin(
        "Δġ/dt",
        (b.gripper_velocity - a.gripper_velocity) / dt,
        g.acceleration,
        ABS_TOL_LINEAR[1],
        &mut worst.acceleration,
    )?;
    lin(
        "Δg̈/dt",
        (b.gripper_acceleration - a.gripper_acceleration) / dt,
        g.jerk,
        ABS_TOL_LINEAR[2],
        &mut worst.jerk,
    )?;
    if !config.workspace.contains(&b.pose.position, 1e-9) {
        return Err(format!(
            "position {:?} outside the workspace",
            b.pose.position
        ));
    }
    if !(0.0..=1.0).contains(&b.gripper) {
        return Err(format!("gripper {} outside [0, 1]", b.gripper));
    }
    Ok(())
}
