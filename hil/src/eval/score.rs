//! The headline score of an episode (lower is better), built so that no failure can score as
//! well as a success.
//!
//! - **Pouring.** A success (nothing spilled, the episode ended before its time limit) scores
//!   the paper's final air column in cm. A failure scores the container's *initial* air column
//!   — what pouring nothing leaves, so the worst any unspilled pour can score — plus the spilled
//!   volume as a height over the mouth (cm). Capping the cup at its capacity made an overflow
//!   read as a perfect 0 cm air column; here it reads as worse than not pouring at all.
//! - **Cabinet.** A success (the door opened at least [`OPENED_RAD`], latched at the end, the
//!   episode ended in time) scores the paper's S. A failure (left unlatched, never opened — a
//!   missed or dropped handle —, or cut off by the time limit) scores S plus
//!   [`CABINET_FAILURE_S`], the S of a door left open at 60° with the cabinet unmoved, which
//!   no clean close comes near.
//!
//! Rates of failure carry a Wilson 95 % interval ([`Rate`]), the interval that keeps its
//! coverage at the small n and extreme rates evaluation tables have.

use std::fmt;

use crate::sim::cabinet::geometry::DOOR;
use crate::sim::task::{Outcome, TaskKind};

/// A cabinet door counts as opened once it swung past this (rad); the experts open to 55–75°.
pub const OPENED_RAD: f64 = 30.0 * std::f64::consts::PI / 180.0;

/// What a cabinet failure adds to its S: the S of a door left open at 60° (0.3 × its free
/// edge's arc in cm), about 9.7.
pub const CABINET_FAILURE_S: f64 = 0.3 * DOOR * 100.0 * (std::f64::consts::PI / 3.0);

/// An episode's outcome and how it ended.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Verdict {
    /// The task's state at the end (after settling).
    pub outcome: Outcome,
    /// The episode was cut off before it ended: by the task's time limit, or by a policy that
    /// gave up (stopped answering).
    pub timed_out: bool,
}

impl Verdict {
    /// A verdict.
    pub fn new(outcome: Outcome, timed_out: bool) -> Self {
        Self { outcome, timed_out }
    }

    /// The task.
    pub fn task(&self) -> TaskKind {
        match self.outcome {
            Outcome::Pour(_) => TaskKind::Pour,
            Outcome::Cabinet(_) => TaskKind::Cabinet,
        }
    }

    /// True for a spill, a door not opened or left unlatched, or a time-out.
    pub fn failed(&self) -> bool {
        self.timed_out || self.outcome.failed()
    }

    /// The headline score, lower is better (pouring in cm, cabinet as S; see the module doc).
    pub fn score(&self) -> f64 {
        match self.outcome {
            Outcome::Pour(p) if self.failed() => {
                100.0 * (p.initial_air_column_m + p.spilled_m3 / p.mouth_area_m2)
            }
            Outcome::Pour(p) => 100.0 * p.air_column_m,
            Outcome::Cabinet(c) if self.failed() => c.score + CABINET_FAILURE_S,
            Outcome::Cabinet(c) => c.score,
        }
    }

    /// The headline score in the units datasets record (pouring in m, cabinet as S).
    pub fn metric(&self) -> f64 {
        match self.task() {
            TaskKind::Pour => self.score() / 100.0,
            TaskKind::Cabinet => self.score(),
        }
    }

    /// The paper's metric where it is meaningful: the final air column (cm) of an unspilled
    /// pour, or S of any cabinet episode; None for a spill.
    pub fn paper_metric(&self) -> Option<f64> {
        match self.outcome {
            Outcome::Pour(p) if p.spilled => None,
            Outcome::Pour(p) => Some(100.0 * p.air_column_m),
            Outcome::Cabinet(c) => Some(c.score),
        }
    }
}

/// k failures in n episodes, with a Wilson score interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rate {
    pub k: usize,
    pub n: usize,
}

impl Rate {
    /// The rate of `k` in `n`.
    pub fn new(k: usize, n: usize) -> Self {
        Self { k, n }
    }

    /// k / n (NaN for n = 0).
    pub fn value(&self) -> f64 {
        self.k as f64 / self.n as f64
    }

    /// The Wilson score interval at 95 % (z = 1.96); (0, 1) for n = 0.
    pub fn wilson95(&self) -> (f64, f64) {
        if self.n == 0 {
            return (0.0, 1.0);
        }
        let z = 1.959_963_984_540_054;
        let (n, p) = (self.n as f64, self.value());
        let centre = p + z * z / (2.0 * n);
        let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt();
        let d = 1.0 + z * z / n;
        (
            ((centre - half) / d).max(0.0),
            ((centre + half) / d).min(1.0),
        )
    }
}

impl fmt::Display for Rate {
    /// `3/20 (5–36 %)`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (lo, hi) = self.wilson95();
        write!(
            f,
            "{}/{} ({:.0}–{:.0} %)",
            self.k,
            self.n,
            100.0 * lo,
            100.0 * hi
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::cabinet::CabinetOutcome;
    use crate::sim::pouring::PourOutcome;

    fn pour(air_cm: f64, spilled_ml: f64) -> Verdict {
        let cap = 0.10;
        Verdict::new(
            Outcome::Pour(PourOutcome {
                air_column_m: air_cm / 100.0,
                spilled_m3: spilled_ml * 1e-6,
                spilled: spilled_ml > 1.0,
                poured_m3: 0.0,
                initial_air_column_m: cap,
                mouth_area_m2: 40e-4,
            }),
            false,
        )
    }

    #[test]
    fn a_spill_scores_worse_than_every_unspilled_pour() {
        let worst_unspilled = pour(10.0, 0.0);
        for spilled in [1.5, 5.0, 100.0] {
            let spill = pour(0.0, spilled);
            assert!(spill.failed());
            assert!(
                spill.score() > worst_unspilled.score(),
                "{spilled} mL: {} vs {}",
                spill.score(),
                worst_unspilled.score()
            );
        }
        // More spilled, worse.
        assert!(pour(0.0, 50.0).score() > pour(0.0, 5.0).score());
        assert_eq!(pour(0.0, 5.0).paper_metric(), None);
        assert_eq!(pour(0.8, 0.0).paper_metric(), Some(0.8));
        // A pour that never finished is a failure whatever its air column.
        let mut late = pour(0.9, 0.0);
        late.timed_out = true;
        assert!(late.failed() && late.score() >= worst_unspilled.score());
    }

    fn cabinet(latched: bool, opened_deg: f64, timed_out: bool) -> Verdict {
        Verdict::new(
            Outcome::Cabinet(CabinetOutcome::new(
                0.0,
                0.002,
                0.2f64.to_radians(),
                latched,
                opened_deg.to_radians(),
            )),
            timed_out,
        )
    }

    #[test]
    fn a_failed_cabinet_episode_scores_worse_than_a_clean_close() {
        let clean = cabinet(true, 65.0, false);
        assert!(!clean.failed());
        for (what, v) in [
            ("left open", cabinet(false, 65.0, false)),
            ("never opened", cabinet(true, 5.0, false)),
            ("timed out", cabinet(true, 65.0, true)),
        ] {
            assert!(v.failed(), "{what}");
            assert!(v.score() > clean.score() + 9.0, "{what}: {}", v.score());
        }
    }

    #[test]
    fn wilson_intervals_match_published_values() {
        // Newcombe (1998), Table I: 15/148 → 0.0624–0.1605; 0/20 → 0–0.1611.
        let (lo, hi) = Rate::new(15, 148).wilson95();
        assert!(
            (lo - 0.0624).abs() < 5e-4 && (hi - 0.1605).abs() < 5e-4,
            "{lo} {hi}"
        );
        let (lo, hi) = Rate::new(0, 20).wilson95();
        assert!(lo == 0.0 && (hi - 0.1611).abs() < 5e-4, "{hi}");
        assert_eq!(Rate::new(7, 20).to_string(), "7/20 (18–57 %)");
    }
}
