//! DART-style noise injection for demonstrations (Laskey et al., "DART: Noise Injection for
//! Robust Imitation Learning", 2017): the expert's target is perturbed on its way to the robot
//! while the dataset records the expert's clean target. The demonstrations then visit the states
//! a learned policy drifts into — and show the expert's correction from each of them — instead
//! of only the expert's own narrow path.
//!
//! Two perturbations, both scaled by one `level` (0 = none, 1 = the recipe's):
//! - **drift**: a slowly wandering offset (Ornstein–Uhlenbeck, correlation time
//!   [`DRIFT_TAU_S`]) of the position ([`POSITION_SIGMA_M`]) and, for pouring, of the tilt
//!   ([`TILT_SIGMA_RAD`]): more or less flow than the expert asked for;
//! - **lapses**: with probability [`LAPSE_PROBABILITY`] per step the robot keeps its previous
//!   target for 1–[`LAPSE_MAX_STEPS`] steps, so an expert's decision (stop pouring, stop
//!   pushing) is executed late — the lag a learned policy's own reaction time produces.

use nalgebra::{UnitQuaternion, Vector3};

use crate::sim::pose::Pose;
use crate::sim::rng::SimRng;
use crate::sim::task::TaskKind;

/// Correlation time of the drift (s).
pub const DRIFT_TAU_S: f64 = 1.0;
/// Stationary standard deviation of the position drift at level 1 (m, per axis).
pub const POSITION_SIGMA_M: f64 = 0.004;
/// Stationary standard deviation of the tilt drift at level 1 (rad): 2°.
pub const TILT_SIGMA_RAD: f64 = 2.0 * std::f64::consts::PI / 180.0;
/// Chance per control step that a lapse starts, at level 1.
pub const LAPSE_PROBABILITY: f64 = 0.04;
/// Longest lapse (control steps).
pub const LAPSE_MAX_STEPS: u64 = 4;
/// Seconds per control step.
const DT: f64 = 0.1;

/// Perturbs the targets of one episode.
#[derive(Debug, Clone)]
pub struct Injector {
    level: f64,
    tilts: bool,
    offset: Vector3<f64>,
    tilt: f64,
    lapse_left: u64,
    last: Option<Pose>,
    rng: SimRng,
}

impl Injector {
    /// An injector at `level` for one episode of `task`, drawing from `seed`.
    pub fn new(level: f64, task: TaskKind, seed: u64) -> Self {
        Self {
            level: level.max(0.0),
            tilts: task == TaskKind::Pour,
            offset: Vector3::zeros(),
            tilt: 0.0,
            lapse_left: 0,
            last: None,
            rng: SimRng::fork(seed, 400),
        }
    }

    /// The target the robot gets for the expert's `clean` target this step.
    pub fn perturb(&mut self, clean: &Pose) -> Pose {
        if self.level == 0.0 {
            return *clean;
        }
        self.advance_drift();
        if self.lapse_left > 0 {
            self.lapse_left -= 1;
        } else if self.rng.chance(LAPSE_PROBABILITY * self.level) {
            self.lapse_left = 1 + (self.rng.uniform() * LAPSE_MAX_STEPS as f64) as u64;
        }
        let target = match self.last {
            Some(last) if self.lapse_left > 0 => last,
            _ => self.drifted(clean),
        };
        self.last = Some(target);
        target
    }

    /// True while the robot is kept at an old target (for tests and reports).
    pub fn in_lapse(&self) -> bool {
        self.lapse_left > 0
    }

    fn advance_drift(&mut self) {
        // Exact OU update over one step: x ← a·x + σ·√(1 − a²)·N(0, 1).
        let a = (-DT / DRIFT_TAU_S).exp();
        let b = (1.0 - a * a).sqrt();
        for i in 0..3 {
            let n = self.rng.normal();
            self.offset[i] = a * self.offset[i] + POSITION_SIGMA_M * self.level * b * n;
        }
        if self.tilts {
            let n = self.rng.normal();
            self.tilt = a * self.tilt + TILT_SIGMA_RAD * self.level * b * n;
        }
    }

    fn drifted(&self, clean: &Pose) -> Pose {
        // The pouring tilt is a rotation about the base x axis (`pouring::pour_rotation`).
        let tilt = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), self.tilt);
        Pose {
            position: clean.position + self.offset,
            orientation: tilt * clean.orientation,
            closure: clean.closure,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::pouring::{pour_rotation, tilt_of};

    fn pose(tilt: f64) -> Pose {
        Pose::new(Vector3::new(0.5, 0.1, 0.2), pour_rotation(tilt), 1.0)
    }

    #[test]
    fn level_zero_passes_targets_through() {
        let mut inj = Injector::new(0.0, TaskKind::Pour, 3);
        for k in 0..50 {
            let p = pose(0.01 * k as f64);
            assert_eq!(inj.perturb(&p), p);
        }
    }

    #[test]
    fn drift_and_lapses_have_their_stated_sizes() {
        let mut inj = Injector::new(1.0, TaskKind::Pour, 7);
        let (mut dx, mut dtilt, mut lapsed) = (Vec::new(), Vec::new(), 0usize);
        let n = 20_000;
        for k in 0..n {
            let clean = pose(0.5 + 0.1 * (k as f64 * 0.01).sin());
            let p = inj.perturb(&clean);
            if inj.in_lapse() {
                lapsed += 1;
                continue;
            }
            dx.push(p.position.x - clean.position.x);
            dtilt.push(tilt_of(&p.orientation) - tilt_of(&clean.orientation));
            assert_eq!(p.closure, clean.closure);
        }
        let sd = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
        assert!(
            (sd(&dx) / POSITION_SIGMA_M - 1.0).abs() < 0.15,
            "{}",
            sd(&dx)
        );
        assert!(
            (sd(&dtilt) / TILT_SIGMA_RAD - 1.0).abs() < 0.15,
            "{}",
            sd(&dtilt)
        );
        // A lapse starts with p = 0.04 and lasts 1 + U{0..3} → 2.5 steps on average.
        let frac = lapsed as f64 / n as f64;
        assert!(frac > 0.05 && frac < 0.15, "{frac}");
    }
}
