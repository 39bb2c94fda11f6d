//! One group of degrees of freedom planned together by Ruckig (translation, rotation vector,
//! or gripper): a time-optimal step towards a target, a braking step, and where braking now
//! would come to rest.
//!
//! Ruckig is used through `calculate` + `Trajectory::at_time` rather than `update`, because
//! the smoother replans from its own exact state every cycle and steps by the measured cycle
//! time, which `update`'s fixed `delta_time` cannot do.

use ruckig::{
    ControlInterface, InputParameter, Result as RuckigResult, Ruckig, Synchronization, Trajectory,
};

use super::limits::AxisLimits;

/// Kinematic state of `N` axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct State<const N: usize> {
    pub p: [f64; N],
    pub v: [f64; N],
    pub a: [f64; N],
}

impl<const N: usize> State<N> {
    /// At rest at `p`.
    pub fn rest(p: [f64; N]) -> Self {
        Self {
            p,
            v: [0.0; N],
            a: [0.0; N],
        }
    }

    pub fn is_finite(&self) -> bool {
        self.p
            .iter()
            .chain(&self.v)
            .chain(&self.a)
            .all(|x| x.is_finite())
    }

    pub fn is_at_rest(&self) -> bool {
        self.v.iter().chain(&self.a).all(|x| *x == 0.0)
    }
}

/// Ruckig refused or failed to plan (reported by its result code).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct PlanFailed(pub i32);

/// One planner: Ruckig in position mode for tracking, in velocity mode for braking.
pub(crate) struct Group<const N: usize> {
    ruckig: Ruckig,
    track: InputParameter,
    brake: InputParameter,
    trajectory: Trajectory,
    sync_fallbacks: u64,
    plans: u64,
}

// SAFETY: the Ruckig, InputParameter and Trajectory C++ objects are plain data plus algorithm
// state with no thread affinity (no thread-locals, no shared pointers handed out); this struct
// owns them exclusively and never shares references across threads, so moving it to another
// thread is sound. The bindings merely do not declare it (cxx opaque types default to !Send).
unsafe impl<const N: usize> Send for Group<N> {}

impl<const N: usize> Group<N> {
    pub fn new(limits: &AxisLimits, rate_hz: f64) -> Self {
        let mut track = InputParameter::new(N);
        track.control_interface = ControlInterface::Position;
        track.synchronization = Synchronization::Time;
        track.max_velocity = vec![limits.velocity; N];
        track.max_acceleration = vec![limits.acceleration; N];
        track.max_jerk = vec![limits.jerk; N];
        let mut brake = InputParameter::new(N);
        brake.control_interface = ControlInterface::Velocity;
        // Each axis stops as fast as it can: the shortest stopping distance per axis, which is
        // what the workspace governor's invariant is stated in.
        brake.synchronization = Synchronization::None;
        brake.max_velocity = vec![limits.velocity; N];
        brake.max_acceleration = vec![limits.acceleration; N];
        brake.max_jerk = vec![limits.jerk; N];
        Self {
            ruckig: Ruckig::new_direct(N, 1.0 / rate_hz),
            track,
            brake,
            trajectory: Trajectory::new_direct(N),
            sync_fallbacks: 0,
            plans: 0,
        }
    }

    /// The state `dt` after `from` on the time-optimal trajectory to `target_p` with velocity
    /// `target_v` (zero target acceleration). `target_v` must be within the velocity limit.
    #[cfg(test)]
    pub fn track_step(
        &mut self,
        from: &State<N>,
        target_p: &[f64; N],
        target_v: &[f64; N],
        dt: f64,
    ) -> Result<State<N>, PlanFailed> {
        self.plan(from, target_p, target_v)?;
        self.sample_plan(dt)
    }

    /// Plans the time-optimal trajectory from `from` to `target_p` with velocity `target_v`
    /// (zero target acceleration) and returns its duration; [`Self::sample_plan`] reads it.
    pub fn plan(
        &mut self,
        from: &State<N>,
        target_p: &[f64; N],
        target_v: &[f64; N],
    ) -> Result<f64, PlanFailed> {
        self.plans += 1;
        set_current(&mut self.track, from);
        self.track.target_position.copy_from_slice(target_p);
        self.track.target_velocity.copy_from_slice(target_v);
        self.track.target_acceleration.fill(0.0);
        let mut result = self.ruckig.calculate(&mut self.track, &mut self.trajectory);
        if result == RuckigResult::ErrorSynchronizationCalculation {
            // The community Ruckig's time synchronisation occasionally finds no common duration
            // (seen with non-zero target velocities); unsynchronised per-axis profiles are as
            // limit-abiding, merely not arriving together.
            self.sync_fallbacks += 1;
            self.track.synchronization = Synchronization::None;
            result = self.ruckig.calculate(&mut self.track, &mut self.trajectory);
            self.track.synchronization = Synchronization::Time;
        }
        match result {
            RuckigResult::Working | RuckigResult::Finished => Ok(self.trajectory.get_duration()),
            other => Err(PlanFailed(other as i32)),
        }
    }

    /// Tracking plans calculated so far (several per cycle while searching an interception).
    pub fn plans(&self) -> u64 {
        self.plans
    }

    /// Plans that needed the unsynchronised fallback.
    pub fn sync_fallbacks(&self) -> u64 {
        self.sync_fallbacks
    }

    /// The state `dt` into the last plan.
    pub fn sample_plan(&self, dt: f64) -> Result<State<N>, PlanFailed> {
        let state = self.sample_at(dt);
        if state.is_finite() {
            Ok(state)
        } else {
            Err(PlanFailed(RuckigResult::Error as i32))
        }
    }

    /// Plans towards a **moving** target: `target_at(L)` is where the reference is `L` seconds
    /// from now (position and velocity). Finds the lookahead `L ∈ [0, horizon]` at which the
    /// time-optimal plan to `target_at(L)` takes `L` (to within `tol`): the plan meets the
    /// reference when the reference gets there. Returns `L`, the plan left for
    /// [`Self::sample_plan`].
    ///
    /// Aiming at where the reference is *now* makes Ruckig back away to gain a run-up whenever
    /// the target moves faster than the arm can accelerate to within the remaining distance, and
    /// aiming a fixed time ahead makes the arm lead the reference by that time. `f(L) =
    /// duration(L) − L` is ≥ 0 at `L = 0`; a root is bracketed by stepping out from the previous
    /// cycle's `L` minus one cycle (the meeting time is absolute), then bisected. In practice
    /// `f` is discontinuous where it changes sign: just below the root the target is too close
    /// to reach at its velocity without a loop (duration ≫ L), just above it a direct plan
    /// arrives about a millisecond early; bisection settles on the first direct plan, i.e. the
    /// arm runs a few ms ahead of the reference (sub-millimetre at policy speeds). Past
    /// `horizon` the reference stands still, so when no root lies before it the plan goes to
    /// the reference's end state.
    pub fn intercept(
        &mut self,
        from: &State<N>,
        target_at: &mut dyn FnMut(f64) -> ([f64; N], [f64; N]),
        guess: f64,
        horizon: f64,
        tol: f64,
    ) -> Result<f64, PlanFailed> {
        let horizon = horizon.max(0.0);
        let mut f = |group: &mut Self, l: f64| -> Result<f64, PlanFailed> {
            let (p, v) = target_at(l);
            Ok(group.plan(from, &p, &v)? - l)
        };
        let accept = |fv: f64| fv.abs() <= tol;
        let g = guess.clamp(0.0, horizon);
        let fg = f(self, g)?;
        if accept(fg) {
            return Ok(g);
        }
        let min_step = (4.0 * tol).max(1e-3);
        // Bracket [lo, hi] with f(lo) > 0 ≥ f(hi).
        let (mut lo, mut hi) = if fg > 0.0 {
            let (mut a, mut step) = (g, min_step);
            loop {
                let b = (a + step).min(horizon);
                let fb = f(self, b)?;
                if accept(fb) {
                    return Ok(b);
                }
                if fb < 0.0 {
                    break (a, b);
                }
                if b >= horizon {
                    // The reference ends before the arm can meet it: go to its end state.
                    return Ok(horizon);
                }
                a = b;
                step *= 2.0;
            }
        } else {
            let (mut b, mut step) = (g, min_step);
            loop {
                let a = (b - step).max(0.0);
                let fa = f(self, a)?;
                if accept(fa) {
                    return Ok(a);
                }
                if fa > 0.0 || a <= 0.0 {
                    break (a, b);
                }
                b = a;
                step *= 2.0;
            }
        };
        for _ in 0..24 {
            if hi - lo <= tol {
                break;
            }
            let m = 0.5 * (lo + hi);
            let fm = f(self, m)?;
            if accept(fm) {
                return Ok(m);
            }
            if fm > 0.0 {
                lo = m;
            } else {
                hi = m;
            }
        }
        // f(hi) ≤ 0: the plan arrives no later than the reference.
        f(self, hi)?;
        Ok(hi)
    }

    /// The state `dt` after `from` while braking to rest as fast as the limits allow.
    pub fn brake_step(&mut self, from: &State<N>, dt: f64) -> Result<State<N>, PlanFailed> {
        if from.is_at_rest() {
            return Ok(*from);
        }
        self.plan_brake(from)?;
        let duration = self.trajectory.get_duration();
        if dt >= duration {
            // Land exactly at rest rather than on a rounding error of it.
            return Ok(State::rest(self.sample_at(duration).p));
        }
        Ok(self.sample_at(dt))
    }

    /// The lowest and the highest position of each axis while braking from `from` to rest.
    ///
    /// Not just where it comes to rest: an axis already decelerating hard from a slow speed
    /// stops, reverses while its acceleration ramps out, and comes to rest short of the point
    /// where it turned.
    pub fn braking_span(&mut self, from: &State<N>) -> Result<([f64; N], [f64; N]), PlanFailed> {
        let (mut low, mut high) = (from.p, from.p);
        if from.is_at_rest() {
            return Ok((low, high));
        }
        self.plan_brake(from)?;
        let duration = self.trajectory.get_duration();
        // Extremes lie at the ends or where a velocity changes sign. Each axis brakes on its
        // own time-optimal profile, which changes sign at most once, long before its end, and
        // only when its acceleration opposes its velocity: otherwise the ends are enough (one
        // sample, the common case near a wall).
        let rest = self.sample_at(duration);
        if (0..N).all(|i| from.v[i] * from.a[i] >= 0.0) {
            for i in 0..N {
                (low[i], high[i]) = (low[i].min(rest.p[i]), high[i].max(rest.p[i]));
            }
            return Ok((low, high));
        }
        const SAMPLES: usize = 32;
        let mut before = (0.0, *from);
        for k in 1..=SAMPLES {
            let t = duration * k as f64 / SAMPLES as f64;
            let now = self.sample_at(t);
            for i in 0..N {
                let mut cover = |p: f64| (low[i], high[i]) = (low[i].min(p), high[i].max(p));
                cover(now.p[i]);
                if before.1.v[i] * now.v[i] < 0.0 {
                    cover(self.turning_position(i, before.0, t));
                }
            }
            before = (t, now);
        }
        Ok((low, high))
    }

    /// Axis `i`'s position where its velocity changes sign inside `(t0, t1)` of the planned
    /// trajectory, by bisection (the velocity is ~0 there, so the position error is second order).
    fn turning_position(&self, i: usize, mut t0: f64, mut t1: f64) -> f64 {
        let sign0 = self.sample_at(t0).v[i].signum();
        for _ in 0..48 {
            let mid = 0.5 * (t0 + t1);
            if self.sample_at(mid).v[i].signum() == sign0 {
                t0 = mid;
            } else {
                t1 = mid;
            }
        }
        self.sample_at(0.5 * (t0 + t1)).p[i]
    }

    fn plan_brake(&mut self, from: &State<N>) -> Result<(), PlanFailed> {
        set_current(&mut self.brake, from);
        self.brake.target_velocity.fill(0.0);
        self.brake.target_acceleration.fill(0.0);
        match self.ruckig.calculate(&mut self.brake, &mut self.trajectory) {
            RuckigResult::Working | RuckigResult::Finished => Ok(()),
            other => Err(PlanFailed(other as i32)),
        }
    }

    fn sample_at(&self, t: f64) -> State<N> {
        let (p, v, a) = self.trajectory.at_time(t);
        let mut state = State::rest([0.0; N]);
        state.p.copy_from_slice(&p[..N]);
        state.v.copy_from_slice(&v[..N]);
        state.a.copy_from_slice(&a[..N]);
        state
    }
}

fn set_current<const N: usize>(input: &mut InputParameter, from: &State<N>) {
    input.current_position.copy_from_slice(&from.p);
    input.current_velocity.copy_from_slice(&from.v);
    input.current_acceleration.copy_from_slice(&from.a);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> AxisLimits {
        AxisLimits::new(0.5, 3.0, 1000.0)
    }

    #[test]
    fn track_reaches_target_within_limits() {
        let l = limits();
        let mut g = Group::<1>::new(&l, 1000.0);
        let mut s = State::rest([0.0]);
        for _ in 0..2000 {
            let next = g.track_step(&s, &[0.3], &[0.0], 1e-3).unwrap();
            assert!(next.v[0].abs() <= l.velocity + 1e-9);
            assert!(next.a[0].abs() <= l.acceleration + 1e-9);
            assert!((next.a[0] - s.a[0]).abs() / 1e-3 <= l.jerk * (1.0 + 1e-9));
            s = next;
        }
        assert!((s.p[0] - 0.3).abs() < 1e-9);
    }

    #[test]
    fn braking_lands_at_rest_where_predicted() {
        let l = limits();
        let mut g = Group::<2>::new(&l, 1000.0);
        let mut s = State {
            p: [0.0, 1.0],
            v: [0.4, -0.2],
            a: [1.0, 0.5],
        };
        let (low, high) = g.braking_span(&s).unwrap();
        for _ in 0..1000 {
            s = g.brake_step(&s, 1e-3).unwrap();
        }
        assert!(s.is_at_rest());
        // Accelerating along the motion, or decelerating gently: the farthest point is where
        // the axis comes to rest.
        assert!((s.p[0] - high[0]).abs() < 1e-9, "{} vs {}", s.p[0], high[0]);
        assert!((s.p[1] - low[1]).abs() < 1e-9, "{} vs {}", s.p[1], low[1]);
        // The conservative bound is indeed an upper bound.
        assert!(high[0] <= l.stopping_distance_from(0.4, 1.0) + 1e-12);
    }

    /// The state a CI property run found (gripper limits, closure units): still opening at
    /// 0.007 /s but decelerating at 4 /s², so it turns about 7.8e-6 below where it started,
    /// just under the lower bound 0, and comes to rest above the turn. The span must reach
    /// down to the turn.
    #[test]
    fn braking_span_covers_the_turn_of_a_hard_deceleration() {
        let l = AxisLimits::new(1.0, 10.0, 1000.0);
        let mut g = Group::<1>::new(&l, 1000.0);
        let mut s = State {
            p: [7.0e-6],
            v: [-0.007056],
            a: [4.0287],
        };
        let (low, high) = g.braking_span(&s).unwrap();
        let mut lowest = s.p[0];
        while !s.is_at_rest() {
            s = g.brake_step(&s, 1e-6).unwrap();
            lowest = lowest.min(s.p[0]);
        }
        assert!(
            lowest < s.p[0] - 1e-7,
            "no turn: {lowest} vs rest {}",
            s.p[0]
        );
        assert!((low[0] - lowest).abs() < 1e-12, "{} vs {lowest}", low[0]);
        assert!(low[0] < 0.0, "the turn {} is inside the bound 0", low[0]);
        assert!(high[0] == 7.0e-6);
        // The closed-form bound covers the excursion back past the start too.
        assert!(7.0e-6 - low[0] <= l.stopping_distance_from(0.007056, 4.0287));
    }
}
