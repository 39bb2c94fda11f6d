//! Helpers shared by the motion tests: poses, chunks, and a limit checker over consecutive
//! setpoints.
#![allow(dead_code)] // each test binary uses a subset

use avp_host::motion::{Action, Limits, Pose, Seconds, Setpoint, SmootherConfig, TimedActions};
use nalgebra::{UnitQuaternion, Vector3};

/// Tool pointing down, the usual table-top orientation.
pub fn down() -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
}

/// A pose in the middle of the default workspace, open.
pub fn home() -> Pose {
    Pose::new(Vector3::new(0.5, 0.0, 0.3), down(), 0.0)
}

/// An action at `p` with orientation `r` and closure `g`.
pub fn action(p: Vector3<f64>, r: UnitQuaternion<f64>, g: f64) -> Action {
    Pose::new(p, r, g).to_vec10()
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
/// Rounding allowed in a finite difference, in ulps of the values differenced.
pub const ROUNDING_ULPS: f64 = 8.0;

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
            Err(format!(
                "{name} = {x} exceeds {lim} at t = {:.6} (dt = {dt:e})",
                b.t.0
            ))
        }
    };
    // A clock that steps back and forth can leave a step of a few ulps of t (1e-15 s): then a
    // difference of values of magnitude `scale` is all rounding, which this much covers.
    let rounding = |scale: f64| ROUNDING_ULPS * f64::EPSILON * scale.abs().max(1.0) / dt;
    // The rate of change from `before` to `after` over the step, within `lim`; the worst
    // fraction counts what exceeds the rounding, so that tiny steps do not inflate it.
    let diff = |name: &str,
                before: f64,
                after: f64,
                lim: f64,
                abs: f64,
                w: &mut f64|
     -> Result<(), String> {
        let (rate, noise) = (
            (after - before) / dt,
            rounding(before.abs().max(after.abs())),
        );
        lin(name, rate, lim, abs + noise, &mut 0.0)?;
        *w = w.max((rate.abs() - noise).max(0.0) / lim);
        Ok(())
    };
    let relative = b.pose.orientation * a.pose.orientation.inverse();
    let (va, vb) = (&a.velocity, &b.velocity);
    let (aa, ab) = (&a.acceleration, &b.acceleration);
    let (t, r, g) = (&l.translation, &l.rotation, &l.gripper);
    let (tl, tr) = (ABS_TOL_LINEAR, ABS_TOL_ROTATION);
    for i in 0..3 {
        lin("v", vb.linear[i], t.velocity, tl[0], &mut worst.velocity)?;
        lin(
            "a",
            ab.linear[i],
            t.acceleration,
            tl[1],
            &mut worst.acceleration,
        )?;
        let (pa, pb) = (a.pose.position[i], b.pose.position[i]);
        diff("Δp/dt", pa, pb, t.velocity, tl[0], &mut worst.velocity)?;
        let (x, y) = (va.linear[i], vb.linear[i]);
        diff(
            "Δv/dt",
            x,
            y,
            t.acceleration,
            tl[1],
            &mut worst.acceleration,
        )?;
        let (x, y) = (aa.linear[i], ab.linear[i]);
        diff("Δa/dt", x, y, t.jerk, tl[2], &mut worst.jerk)?;

        lin("ω", vb.angular[i], r.velocity, tr[0], &mut worst.velocity)?;
        lin(
            "ω̇",
            ab.angular[i],
            r.acceleration,
            tr[1],
            &mut worst.acceleration,
        )?;
        // The relative rotation of two unit quaternions: an angle from values of magnitude 1.
        let turned = relative.scaled_axis()[i];
        diff("Δφ/dt", 0.0, turned, r.velocity, tr[0], &mut worst.velocity)?;
        let (x, y) = (va.angular[i], vb.angular[i]);
        diff(
            "Δω/dt",
            x,
            y,
            r.acceleration,
            tr[1],
            &mut worst.acceleration,
        )?;
        let (x, y) = (aa.angular[i], ab.angular[i]);
        diff("Δω̇/dt", x, y, r.jerk, tr[2], &mut worst.jerk)?;
    }
    lin(
        "ġ",
        b.gripper_velocity,
        g.velocity,
        tl[0],
        &mut worst.velocity,
    )?;
    let g2 = b.gripper_acceleration;
    lin("g̈", g2, g.acceleration, tl[1], &mut worst.acceleration)?;
    diff(
        "Δg/dt",
        a.pose.closure,
        b.pose.closure,
        g.velocity,
        tl[0],
        &mut worst.velocity,
    )?;
    let (x, y) = (a.gripper_velocity, b.gripper_velocity);
    diff(
        "Δġ/dt",
        x,
        y,
        g.acceleration,
        tl[1],
        &mut worst.acceleration,
    )?;
    let (x, y) = (a.gripper_acceleration, b.gripper_acceleration);
    diff("Δg̈/dt", x, y, g.jerk, tl[2], &mut worst.jerk)?;
    if !config.workspace.contains(&b.pose.position, 1e-9) {
        return Err(format!(
            "position {:?} outside the workspace",
            b.pose.position
        ));
    }
    if !(0.0..=1.0).contains(&b.pose.closure) {
        return Err(format!("gripper {} outside [0, 1]", b.pose.closure));
    }
    Ok(())
}
