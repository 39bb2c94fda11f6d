//! The online smoother: policy chunks in, jerk-limited setpoints out (the method is described
//! in [`crate::motion`]).

use nalgebra::{UnitQuaternion, Vector3};

use super::group::{Group, PlanFailed, State};
use super::limits::{AxisLimits, Limits, LimitsError};
use super::reference::{Knot, Reference};
use super::rotation::{exp, left_jacobian, left_jacobian_inverse, log_hinted};
use super::{Pose, Seconds, Setpoint, TimedActions, Twist, EXECUTED_ACTIONS};
use crate::safety::{validate_action, ActionBounds, ChunkError, SafeAction, Workspace};

/// Target speeds stay this fraction of the limit below it: Ruckig refuses a target velocity
/// above its limit, and the margin leaves room to catch up with a moving reference.
const TARGET_SPEED_FRACTION: f64 = 0.95;
/// Slack (m, closure) for the box checks, far below anything physical: it only absorbs
/// floating-point rounding of positions that sit exactly on a wall.
const BOX_TOL: f64 = 1e-9;

/// How the smoother is set up. Fixed for its life: nothing downstream can loosen it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SmootherConfig {
    /// Per-axis kinematic limits of the setpoints.
    pub limits: Limits,
    /// The box the end effector stays in.
    pub workspace: Workspace,
    /// What counts as plausible policy output.
    pub action_bounds: ActionBounds,
    /// Setpoints per second (500 … 10 000).
    pub rate_hz: f64,
    /// Actions of a chunk executed (N_a); one more, if present, shapes the last one's velocity.
    pub executed_actions: usize,
    /// Longest time integrated in one step: after a stall the plan resumes from where it was
    /// rather than jumping ahead.
    pub max_step: Seconds,
}

impl Default for SmootherConfig {
    /// Default limits and workspace, 1 kHz, N_a = 8, steps of at most 20 ms.
    fn default() -> Self {
        Self {
            limits: Limits::default(),
            workspace: Workspace::default(),
            action_bounds: ActionBounds::default(),
            rate_hz: 1000.0,
            executed_actions: EXECUTED_ACTIONS,
            max_step: Seconds(0.02),
        }
    }
}

/// A smoother that cannot be built.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum SmootherError {
    /// The limits are invalid or beyond the Panda's.
    #[error(transparent)]
    Limits(#[from] LimitsError),
    /// The rate is outside 500 … 10 000 Hz.
    #[error("streaming rate {0} Hz is outside 500..=10000")]
    Rate(f64),
    /// The configuration is inconsistent (no executed actions, or a bad step bound).
    #[error("invalid smoother configuration: {0}")]
    Config(&'static str),
    /// The starting pose is not finite.
    #[error("the starting pose is not finite")]
    NonFiniteStart,
    /// The starting position is outside the workspace: move the arm inside first.
    #[error("the starting position {0:?} is outside the workspace")]
    StartOutsideWorkspace([f64; 3]),
}

/// What the smoother is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotionMode {
    /// Following the reference of the last accepted chunk (and settling at its end).
    Tracking,
    /// Decelerating to rest after [`Smoother::hold`].
    Braking,
    /// At rest, holding the pose (at start, and after braking).
    Holding,
}

/// What [`Smoother::set_chunk`] did with a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkReport {
    /// Actions that became knots of the new reference.
    pub executed: usize,
    /// Executed actions dropped because their time had passed.
    pub dropped_stale: usize,
    /// Actions whose position or closure was clamped into the workspace.
    pub clamped: usize,
    /// Actions past N_a + 1, ignored.
    pub ignored: usize,
}

/// Counters over the smoother's life.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SmootherStats {
    /// Setpoints produced.
    pub steps: u64,
    /// Chunks accepted.
    pub chunks_accepted: u64,
    /// Chunks refused.
    pub chunks_rejected: u64,
    /// Actions dropped as stale.
    pub stale_actions: u64,
    /// Actions clamped into the workspace.
    pub clamped_actions: u64,
    /// Cycles in which the workspace governor braked instead of tracking.
    pub governor_brakes: u64,
    /// Ruckig calculations that failed (then braked, or froze as a last resort).
    pub plan_failures: u64,
    /// Setpoints the final box clamp had to move (the safety net; 0 in every test).
    pub safety_net_clamps: u64,
    /// Steps whose time was not after the previous step's.
    pub clock_anomalies: u64,
    /// Plans for which Ruckig's time synchronisation failed and per-axis profiles were used.
    pub sync_fallbacks: u64,
    /// Ruckig tracking calculations, all groups (about 3 per step in steady tracking; more
    /// while an interception is searched after a new chunk).
    pub plans: u64,
}

/// Rotational state: orientation with base-frame angular velocity and acceleration.
#[derive(Debug, Clone, Copy)]
struct Spin {
    r: UnitQuaternion<f64>,
    w: Vector3<f64>,
    alpha: Vector3<f64>,
}

/// Jerk-limited online smoother (see [`crate::motion`] for the method). `Send`, not `Sync`:
/// one thread steps it.
pub struct Smoother {
    config: SmootherConfig,
    translation: Group<3>,
    rotation: Group<3>,
    gripper: Group<1>,
    t: Seconds,
    pos: State<3>,
    spin: Spin,
    grip: State<1>,
    mode: MotionMode,
    reference: Option<Reference>,
    rotation_hint: Vector3<f64>,
    /// Each group's interception lookahead of the last cycle (translation, rotation, gripper):
    /// the warm start of [`Group::intercept`].
    lookahead: [f64; 3],
    last: Setpoint,
    stats: SmootherStats,
}

impl Smoother {
    /// A smoother at rest at `pose` (with its closure) at time `t0` ([`MotionMode::Holding`]
    /// until the first chunk).
    pub fn new(config: SmootherConfig, t0: Seconds, pose: Pose) -> Result<Self, SmootherError> {
        validate_config(&config)?;
        let limits = config.limits;
        let mut smoother = Self {
            config,
            translation: Group::new(&limits.translation, config.rate_hz),
            rotation: Group::new(&chart_limits(&config), config.rate_hz),
            gripper: Group::new(&limits.gripper, config.rate_hz),
            t: t0,
            pos: State::rest([0.0; 3]),
            spin: Spin {
                r: UnitQuaternion::identity(),
                w: Vector3::zeros(),
                alpha: Vector3::zeros(),
            },
            grip: State::rest([0.0]),
            mode: MotionMode::Holding,
            reference: None,
            rotation_hint: Vector3::zeros(),
            lookahead: [0.0; 3],
            last: rest_setpoint(t0, &pose),
            stats: SmootherStats::default(),
        };
        smoother.reset(t0, pose)?;
        Ok(smoother)
    }

    /// Re-anchors the smoother at rest at `pose` (e.g. the measured pose, after the NUC refused
    /// to resume from a hold); drops the plan.
    pub fn reset(&mut self, t: Seconds, pose: Pose) -> Result<(), SmootherError> {
        if !pose.is_finite() || !t.0.is_finite() {
            return Err(SmootherError::NonFiniteStart);
        }
        if !self.config.workspace.contains(&pose.position, BOX_TOL) {
            return Err(SmootherError::StartOutsideWorkspace(pose.position.into()));
        }
        let closure = pose.closure.clamp(0.0, 1.0);
        self.t = t;
        self.pos = State::rest(pose.position.into());
        self.spin = Spin {
            r: pose.orientation,
            w: Vector3::zeros(),
            alpha: Vector3::zeros(),
        };
        self.grip = State::rest([closure]);
        self.mode = MotionMode::Holding;
        self.reference = None;
        self.rotation_hint = Vector3::zeros();
        self.lookahead = [0.0; 3];
        self.last = rest_setpoint(t, &pose);
        Ok(())
    }

    /// Replaces the plan with `chunk` (see [`TimedActions`]). Actions whose time is not after
    /// the last step's are stale and dropped. A refused chunk leaves the current plan (or the
    /// hold) as it was.
    pub fn set_chunk(&mut self, chunk: &TimedActions) -> Result<ChunkReport, ChunkError> {
        let result = self.plan_chunk(chunk);
        match &result {
            Ok(report) => {
                self.stats.chunks_accepted += 1;
                self.stats.stale_actions += report.dropped_stale as u64;
                self.stats.clamped_actions += report.clamped as u64;
            }
            Err(ChunkError::AllStale { dropped }) => {
                self.stats.chunks_rejected += 1;
                self.stats.stale_actions += *dropped as u64;
            }
            Err(_) => self.stats.chunks_rejected += 1,
        }
        result
    }

    /// Smooth stop: decelerate to rest within the limits, then hold. Idempotent; the next
    /// accepted chunk resumes.
    pub fn hold(&mut self) {
        self.reference = None;
        if self.mode == MotionMode::Tracking {
            self.mode = MotionMode::Braking;
        }
    }

    /// Advances to `now` and returns the setpoint for it. A `now` not after the previous step
    /// returns the previous setpoint unchanged.
    pub fn step(&mut self, now: Seconds) -> Setpoint {
        let elapsed = now.0 - self.t.0;
        // NaN counts as "not after": `elapsed > 0.0` is false for it.
        if elapsed.is_nan() || elapsed <= 0.0 {
            self.stats.clock_anomalies += u64::from(elapsed != 0.0);
            return self.last;
        }
        let dt = elapsed.min(self.config.max_step.0);
        self.t = now;
        match self.mode {
            MotionMode::Tracking => self.track(now, dt),
            MotionMode::Braking => self.brake(dt),
            MotionMode::Holding => {}
        }
        self.apply_safety_net();
        self.stats.steps += 1;
        self.stats.sync_fallbacks = self.translation.sync_fallbacks()
            + self.rotation.sync_fallbacks()
            + self.gripper.sync_fallbacks();
        self.stats.plans = self.translation.plans() + self.rotation.plans() + self.gripper.plans();
        self.last = self.setpoint();
        self.last
    }

    /// The last setpoint produced.
    pub fn last_setpoint(&self) -> &Setpoint {
        &self.last
    }

    /// The current mode.
    pub fn mode(&self) -> MotionMode {
        self.mode
    }

    /// Counters so far.
    pub fn stats(&self) -> &SmootherStats {
        &self.stats
    }

    /// The configuration in force.
    pub fn config(&self) -> &SmootherConfig {
        &self.config
    }

    /// When the current reference ends (its last knot), if tracking.
    pub fn plan_end(&self) -> Option<Seconds> {
        self.reference.as_ref().map(|r| Seconds(r.end()))
    }

    fn plan_chunk(&mut self, chunk: &TimedActions) -> Result<ChunkReport, ChunkError> {
        if chunk.actions.is_empty() {
            return Err(ChunkError::Empty);
        }
        let exec = self.config.executed_actions;
        let considered = &chunk.actions[..chunk.actions.len().min(exec + 1)];
        let mut safe: Vec<(Seconds, SafeAction)> = Vec::with_capacity(considered.len());
        for (index, timed) in considered.iter().enumerate() {
            let after_previous = safe.last().is_none_or(|(t, _)| timed.t.0 > t.0);
            if !timed.t.0.is_finite() || !after_previous {
                return Err(ChunkError::BadTime { index, t: timed.t });
            }
            let action = validate_action(
                &timed.action,
                &self.config.workspace,
                &self.config.action_bounds,
            )
            .map_err(|error| ChunkError::InvalidAction { index, error })?;
            safe.push((timed.t, action));
        }
        let executed = safe.len().min(exec);
        let dropped_stale = safe[..executed]
            .iter()
            .take_while(|(t, _)| t.0 <= self.t.0)
            .count();
        if dropped_stale == executed {
            return Err(ChunkError::AllStale {
                dropped: dropped_stale,
            });
        }
        let knot = |(t, a): &(Seconds, SafeAction)| {
            Knot::at(t.0, a.pose.position, a.pose.orientation, a.pose.closure)
        };
        let knots: Vec<Knot> = safe[dropped_stale..executed].iter().map(knot).collect();
        let after = safe.get(executed).map(knot);
        let start = Knot {
            v: Vector3::from(self.pos.v),
            w: self.spin.w,
            gv: self.grip.v[0],
            ..Knot::at(
                self.t.0,
                Vector3::from(self.pos.p),
                self.spin.r,
                self.grip.p[0],
            )
        };
        self.reference = Some(Reference::new(
            start,
            &knots,
            after.as_ref(),
            &self.config.limits,
            TARGET_SPEED_FRACTION,
        ));
        self.mode = MotionMode::Tracking;
        Ok(ChunkReport {
            executed: knots.len(),
            dropped_stale,
            clamped: safe.iter().filter(|(_, a)| a.clamped).count(),
            ignored: chunk.actions.len() - considered.len(),
        })
    }

    fn track(&mut self, now: Seconds, dt: f64) {
        let Some(reference) = self.reference.as_ref() else {
            self.mode = MotionMode::Braking;
            return self.brake(dt);
        };
        let limits = self.config.limits;
        let ws = self.config.workspace;
        let (lo, hi): ([f64; 3], [f64; 3]) = (ws.min().into(), ws.max().into());
        let horizon = reference.end() - now.0;
        let tol = 0.5 * dt;

        let mut translation_at = |l: f64| {
            let s = reference.sample(now.0 + l);
            bounded_target(&s.p.into(), &s.v.into(), &lo, &hi, &limits.translation)
        };
        let guess = self.lookahead[0] - dt;
        let (pos, l) = governed_step(
            &mut self.translation,
            &self.pos,
            &mut translation_at,
            guess,
            horizon,
            tol,
            dt,
            &lo,
            &hi,
            &limits.translation,
            &mut self.stats,
        );
        (self.pos, self.lookahead[0]) = (pos, l);

        let mut gripper_at = |l: f64| {
            let s = reference.sample(now.0 + l);
            bounded_target(&[s.g], &[s.gv], &[0.0], &[1.0], &limits.gripper)
        };
        let guess = self.lookahead[2] - dt;
        let (grip, l) = governed_step(
            &mut self.gripper,
            &self.grip,
            &mut gripper_at,
            guess,
            horizon,
            tol,
            dt,
            &[0.0],
            &[1.0],
            &limits.gripper,
            &mut self.stats,
        );
        (self.grip, self.lookahead[2]) = (grip, l);

        let end = reference.sample(f64::INFINITY);
        let (end_p, end_g) = (
            bounded_target(&end.p.into(), &[0.0; 3], &lo, &hi, &limits.translation).0,
            [end.g.clamp(0.0, 1.0)],
        );
        let ended = now.0 > reference.end();
        self.spin = self.rotation_track_step(now, dt);
        if ended {
            self.settle_if_done(&end_p, &end_g);
        }
    }

    /// After the reference's end, once the setpoint has come to rest on the final target,
    /// switch to holding instead of replanning a null motion every cycle.
    fn settle_if_done(&mut self, tp: &[f64; 3], gp: &[f64; 1]) {
        const REST: f64 = 1e-9;
        let still = |v: &[f64]| v.iter().all(|x| x.abs() < REST);
        let pos_done = still(&self.pos.v)
            && still(&self.pos.a)
            && (0..3).all(|i| (self.pos.p[i] - tp[i]).abs() < REST);
        let grip_done =
            still(&self.grip.v) && still(&self.grip.a) && (self.grip.p[0] - gp[0]).abs() < REST;
        let spin_done = self.spin.w.norm() < REST
            && self.spin.alpha.norm() < REST
            && self.rotation_hint.norm() < REST;
        if pos_done && grip_done && spin_done {
            self.pos = State::rest(*tp);
            self.grip = State::rest(*gp);
            self.spin.w = Vector3::zeros();
            self.spin.alpha = Vector3::zeros();
            self.reference = None;
            self.mode = MotionMode::Holding;
        }
    }

    /// One rotation cycle: intercept the reference in the rotation-vector chart anchored at the
    /// current setpoint orientation, step, and map back (see [`crate::motion`]).
    fn rotation_track_step(&mut self, now: Seconds, dt: f64) -> Spin {
        let Some(reference) = self.reference.as_ref() else {
            return self.spin;
        };
        let hint = if self.spin.w.norm() > 1e-6 {
            self.spin.w
        } else {
            self.rotation_hint
        };
        let r_c = self.spin.r;
        let vmax = chart_limits(&self.config).velocity * TARGET_SPEED_FRACTION;
        let chart_target = |l: f64| {
            let s = reference.sample(now.0 + l);
            let phi = log_hinted(&(s.r * r_c.inverse()), &hint);
            let rate = (left_jacobian_inverse(&phi) * s.w).map(|x| x.clamp(-vmax, vmax));
            (phi, rate)
        };
        let mut target_at = |l: f64| {
            let (phi, rate) = chart_target(l);
            (phi.into(), rate.into())
        };
        let from = self.spin_chart_state();
        let horizon = reference.end() - now.0;
        let guess = self.lookahead[1] - dt;
        let mut plan = |from: &State<3>| {
            let l = self
                .rotation
                .intercept(from, &mut target_at, guess, horizon, 0.5 * dt)?;
            Ok((self.rotation.sample_plan(dt)?, l))
        };
        // The mapping back from the previous chart can leave ω̇ a hair above the chart's
        // limits (≤ ½|φ̇||φ̈|·dt), from which Ruckig's community edition occasionally fails to
        // plan (ErrorExecutionTimeCalculation); then plan from the state clamped to them.
        let planned = plan(&from).or_else(|_: PlanFailed| {
            let l = chart_limits(&self.config);
            let clamped = State {
                p: from.p,
                v: from.v.map(|x| x.clamp(-l.velocity, l.velocity)),
                a: from.a.map(|x| x.clamp(-l.acceleration, l.acceleration)),
            };
            plan(&clamped)
        });
        let next = match planned {
            Ok((next, l)) => {
                self.lookahead[1] = l;
                self.rotation_hint = chart_target(l).0;
                next
            }
            Err(PlanFailed(_)) => {
                self.stats.plan_failures += 1;
                brake_or_freeze(&mut self.rotation, &from, dt, &mut self.stats)
            }
        };
        self.spin_from_chart(&next)
    }

    fn brake(&mut self, dt: f64) {
        self.pos = brake_or_freeze(&mut self.translation, &self.pos, dt, &mut self.stats);
        self.grip = brake_or_freeze(&mut self.gripper, &self.grip, dt, &mut self.stats);
        let from = self.spin_chart_state();
        let next = brake_or_freeze(&mut self.rotation, &from, dt, &mut self.stats);
        self.spin = self.spin_from_chart(&next);
        if self.pos.is_at_rest() && self.grip.is_at_rest() && next.is_at_rest() {
            self.mode = MotionMode::Holding;
        }
    }

    /// The rotational state in the chart anchored at the current orientation: φ = 0, so
    /// φ̇ = ω and φ̈ = ω̇ exactly.
    fn spin_chart_state(&self) -> State<3> {
        State {
            p: [0.0; 3],
            v: self.spin.w.into(),
            a: self.spin.alpha.into(),
        }
    }

    /// Back from the chart: `R = exp(φ) R_c`, `ω = J_l(φ) φ̇`, `ω̇ ≈ J_l(φ) φ̈` (the dropped
    /// `J̇_l φ̇` term is `O(|φ| |φ̇|²)`, about 1e-3 rad/s² per cycle at the default limits).
    fn spin_from_chart(&self, s: &State<3>) -> Spin {
        let phi = Vector3::from(s.p);
        let jl = left_jacobian(&phi);
        let at_rest = s.is_at_rest();
        Spin {
            r: UnitQuaternion::new_normalize((exp(&phi) * self.spin.r).into_inner()),
            w: if at_rest {
                Vector3::zeros()
            } else {
                jl * Vector3::from(s.v)
            },
            alpha: if at_rest {
                Vector3::zeros()
            } else {
                jl * Vector3::from(s.a)
            },
        }
    }

    /// The last line of defence: a setpoint outside the box is put back on the wall with no
    /// motion across it. The governor makes this unreachable; it is counted if it ever fires.
    fn apply_safety_net(&mut self) {
        let ws = self.config.workspace;
        let p = Vector3::from(self.pos.p);
        if !ws.contains(&p, BOX_TOL) {
            self.stats.safety_net_clamps += 1;
            let inside = ws.clamp(&p);
            for i in 0..3 {
                if inside[i] != p[i] {
                    self.pos.p[i] = inside[i];
                    self.pos.v[i] = 0.0;
                    self.pos.a[i] = 0.0;
                }
            }
        }
        let g = self.grip.p[0];
        if !(-BOX_TOL..=1.0 + BOX_TOL).contains(&g) {
            self.stats.safety_net_clamps += 1;
            self.grip = State::rest([g.clamp(0.0, 1.0)]);
        }
        // Rounding at the ends (1e-20 past 0 or 1) is snapped so that the closure sent is
        // always in [0, 1]; no motion changes.
        self.grip.p[0] = self.grip.p[0].clamp(0.0, 1.0);
        for i in 0..3 {
            self.pos.p[i] = self.pos.p[i].clamp(ws.min()[i], ws.max()[i]);
        }
    }

    fn setpoint(&self) -> Setpoint {
        Setpoint {
            t: self.t,
            pose: Pose::new(Vector3::from(self.pos.p), self.spin.r, self.grip.p[0]),
            velocity: Twist {
                linear: Vector3::from(self.pos.v),
                angular: self.spin.w,
            },
            acceleration: Twist {
                linear: Vector3::from(self.pos.a),
                angular: self.spin.alpha,
            },
            gripper_velocity: self.grip.v[0],
            gripper_acceleration: self.grip.a[0],
            mode: self.mode,
        }
    }
}

fn validate_config(config: &SmootherConfig) -> Result<(), SmootherError> {
    config.limits.validate()?;
    if !(500.0..=10_000.0).contains(&config.rate_hz) {
        return Err(SmootherError::Rate(config.rate_hz));
    }
    if config.executed_actions == 0 {
        return Err(SmootherError::Config("executed_actions must be at least 1"));
    }
    if !(config.max_step.0 > 0.0 && config.max_step.0 <= 0.1) {
        return Err(SmootherError::Config("max_step must be within (0, 0.1] s"));
    }
    Ok(())
}

/// The limits Ruckig plans the rotation vector with: the configured ones shrunk by the worst
/// distortion of the chart over one step. Mapping back, `ω = J_l(φ) φ̇` and `ω̇ ≈ J_l(φ) φ̈`
/// differ from `φ̇`, `φ̈` by at most `½|φ|` relatively (`J_l = I + ½[φ]× + O(|φ|²)`), and
/// `|φ| ≤ √3 · v_max · max_step` after one step; shrinking by `1 − ½√3 · v_max · max_step`
/// (1.7 % at the defaults) keeps the mapped rates within the configured per-axis limits.
fn chart_limits(config: &SmootherConfig) -> AxisLimits {
    let r = config.limits.rotation;
    let shrink = 1.0 - 0.5 * 3f64.sqrt() * r.velocity * config.max_step.0;
    // Jerk: 1 % off for the chart terms (½|ω||ω̇| ≈ 9 rad/s³ at the defaults).
    AxisLimits::new(r.velocity * shrink, r.acceleration * shrink, r.jerk * 0.99)
}

fn rest_setpoint(t: Seconds, pose: &Pose) -> Setpoint {
    Setpoint {
        t,
        pose: Pose {
            closure: pose.closure.clamp(0.0, 1.0),
            ..*pose
        },
        velocity: Twist::default(),
        acceleration: Twist::default(),
        gripper_velocity: 0.0,
        gripper_acceleration: 0.0,
        mode: MotionMode::Holding,
    }
}

/// A target inside `[lo, hi]` whose velocity Ruckig accepts and from which the axis can still
/// stop before the wall: clamp the position, cap the speed below the limit, and cap the
/// outward speed to what stops within the distance left.
fn bounded_target<const N: usize>(
    p: &[f64; N],
    v: &[f64; N],
    lo: &[f64; N],
    hi: &[f64; N],
    limits: &AxisLimits,
) -> ([f64; N], [f64; N]) {
    let vmax = limits.velocity * TARGET_SPEED_FRACTION;
    let mut tp = [0.0; N];
    let mut tv = [0.0; N];
    for i in 0..N {
        tp[i] = p[i].clamp(lo[i], hi[i]);
        let speed = v[i].clamp(-vmax, vmax);
        tv[i] = if speed > 0.0 {
            speed.min(limits.speed_to_stop_within(hi[i] - tp[i]))
        } else {
            speed.max(-limits.speed_to_stop_within(tp[i] - lo[i]))
        };
    }
    (tp, tv)
}

/// A tracking step (intercepting the moving reference) that keeps the invariant "braking
/// from the setpoint stops inside the box": if the tracking candidate breaks it, brake from the
/// current state instead (which keeps it, since braking from a state that satisfies it is the
/// same braking trajectory one cycle on). Returns the new state and the lookahead used.
#[allow(clippy::too_many_arguments)]
fn governed_step<const N: usize>(
    group: &mut Group<N>,
    from: &State<N>,
    target_at: &mut dyn FnMut(f64) -> ([f64; N], [f64; N]),
    guess: f64,
    horizon: f64,
    tol: f64,
    dt: f64,
    lo: &[f64; N],
    hi: &[f64; N],
    limits: &AxisLimits,
    stats: &mut SmootherStats,
) -> (State<N>, f64) {
    let planned = group
        .intercept(from, target_at, guess, horizon, tol)
        .and_then(|l| Ok((group.sample_plan(dt)?, l)));
    let (candidate, l) = match planned {
        Ok(c) => c,
        Err(PlanFailed(_)) => {
            stats.plan_failures += 1;
            return (brake_or_freeze(group, from, dt, stats), 0.0);
        }
    };
    if can_stop_inside(group, &candidate, lo, hi, limits) {
        (candidate, l)
    } else {
        stats.governor_brakes += 1;
        (brake_or_freeze(group, from, dt, stats), 0.0)
    }
}

/// Whether `s` is inside `[lo, hi]` and braking from it now stays inside all the way to rest:
/// a conservative closed-form bound first (cheap, decides almost every cycle away from the
/// walls), the span of Ruckig's exact braking trajectory otherwise.
fn can_stop_inside<const N: usize>(
    group: &mut Group<N>,
    s: &State<N>,
    lo: &[f64; N],
    hi: &[f64; N],
    limits: &AxisLimits,
) -> bool {
    // A long step can carry a tracking plan across a wall between two samples even though
    // braking from the previous sample would have stopped short: then this one is outside.
    if !(0..N).all(|i| s.p[i] >= lo[i] - BOX_TOL && s.p[i] <= hi[i] + BOX_TOL) {
        return false;
    }
    let clearly = (0..N).all(|i| {
        let d = limits.stopping_distance_from(s.v[i].abs(), s.a[i]);
        s.p[i] - d >= lo[i] && s.p[i] + d <= hi[i]
    });
    if clearly {
        return true;
    }
    match group.braking_span(s) {
        Ok((low, high)) => (0..N).all(|i| low[i] >= lo[i] - BOX_TOL && high[i] <= hi[i] + BOX_TOL),
        Err(_) => false,
    }
}

/// Brake one cycle; if even that cannot be planned, stop dead (counted as a failure).
fn brake_or_freeze<const N: usize>(
    group: &mut Group<N>,
    from: &State<N>,
    dt: f64,
    stats: &mut SmootherStats,
) -> State<N> {
    group.brake_step(from, dt).unwrap_or_else(|PlanFailed(_)| {
        stats.plan_failures += 1;
        State::rest(from.p)
    })
}
