//! What happened in one closed-loop episode, for its picture ([`crate::eval::episode_plot`]) and for
//! looking into why a policy did what it did: the decisive privileged state and the tilt at
//! every control step, every wire frame the host received, and the controller's holds and
//! refused chunks, all on one time axis (seconds from the episode's start).

use serde::{Deserialize, Serialize};

use crate::actors::expert::PourExpert;
use crate::sim::pose::Pose;
use crate::sim::pouring::tilt_of;
use crate::sim::task::{Privileged, TaskKind};
use crate::sim::world::EpisodeSpec;

/// One control step (10 Hz).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TraceStep {
    /// Time since the episode's start (s).
    pub t_s: f64,
    /// Pouring: the air column (m); cabinet: the door angle (rad).
    pub decisive: f64,
    /// Tilt of the commanded and of the measured end effector from the pouring pose's
    /// upright (rad).
    pub tilt_commanded: f64,
    pub tilt_measured: f64,
    /// Pouring: outflow at the lip (m³/s); cabinet: 1 while latched, else 0.
    pub flow_or_latched: f64,
    /// The commanded end-effector position (m, robot base frame) and gripper closure (0 open,
    /// 1 closed): where a policy went, for the episodes a picture does not explain.
    #[serde(default)]
    pub position_commanded: [f64; 3],
    #[serde(default)]
    pub closure_commanded: f64,
}

/// An episode's trace.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeTrace {
    pub task: String,
    pub container: String,
    pub seed: u64,
    /// The expert's target air column for this seed (m), for pouring.
    pub expert_goal: Option<f64>,
    pub steps: Vec<TraceStep>,
    /// Wire frames as the host received them, 10 ms apart, the first at `frames_t0_s`.
    pub frames: Vec<Vec<u8>>,
    pub frames_t0_s: f64,
    /// Holds of the robot: (time, why).
    pub holds: Vec<(f64, String)>,
    /// Chunks the controller refused: (time, why).
    pub refused: Vec<(f64, String)>,
}

impl EpisodeTrace {
    /// An empty trace for `spec`.
    pub fn new(spec: &EpisodeSpec) -> Self {
        Self {
            task: spec.task.name().into(),
            container: spec.container.numeral().into(),
            seed: spec.seed,
            expert_goal: (spec.task == TaskKind::Pour)
                .then(|| PourExpert::new(spec.seed).target_air()),
            steps: Vec::new(),
            frames: Vec::new(),
            frames_t0_s: 0.0,
            holds: Vec::new(),
            refused: Vec::new(),
        }
    }

    /// Records a control step.
    pub fn step(&mut self, t_s: f64, commanded: &Pose, measured: &Pose, privileged: &Privileged) {
        let (decisive, flow_or_latched) = match privileged {
            Privileged::Pour(p) => (p.air_column, p.flow_out),
            Privileged::Cabinet(c) => (c.theta, f64::from(u8::from(c.latched))),
        };
        self.steps.push(TraceStep {
            t_s,
            decisive,
            tilt_commanded: tilt_of(&commanded.orientation),
            tilt_measured: tilt_of(&measured.orientation),
            flow_or_latched,
            position_commanded: commanded.position.into(),
            closure_commanded: commanded.closure,
        });
    }

    /// When liquid first and last left the lip (s), for pouring.
    pub fn pour_span(&self) -> Option<(f64, f64)> {
        if self.task != TaskKind::Pour.name() {
            return None;
        }
        let flowing = |s: &&TraceStep| s.flow_or_latched > 1e-6;
        let first = self.steps.iter().find(flowing)?;
        let last = self.steps.iter().rev().find(flowing)?;
        Some((first.t_s, last.t_s))
    }

    /// When the latch engaged after the door had been opened (s), for the cabinet.
    pub fn latch_time(&self) -> Option<f64> {
        if self.task != TaskKind::Cabinet.name() {
            return None;
        }
        let opened = self.steps.iter().position(|s| s.flow_or_latched < 0.5)?;
        self.steps[opened..]
            .iter()
            .find(|s| s.flow_or_latched > 0.5)
            .map(|s| s.t_s)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::sim::container::ContainerId;

    /// A made-up trace of `task` with one 100 ms step per `flow_or_latched` value (a 5 cm
    /// air column or door angle, a 0.3 rad tilt).
    pub(crate) fn trace(task: TaskKind, flow_or_latched: &[f64]) -> EpisodeTrace {
        let spec = EpisodeSpec {
            task,
            container: ContainerId::I,
            seed: 1,
        };
        let mut t = EpisodeTrace::new(&spec);
        t.steps = flow_or_latched
            .iter()
            .enumerate()
            .map(|(i, &f)| TraceStep {
                t_s: i as f64 * 0.1,
                decisive: 0.05,
                tilt_commanded: 0.3,
                tilt_measured: 0.29,
                flow_or_latched: f,
                position_commanded: [0.5, 0.0, 0.2],
                closure_commanded: 0.0,
            })
            .collect();
        t
    }

    #[test]
    fn pouring_has_a_pour_span_and_the_cabinet_a_latch_click() {
        let pour = trace(TaskKind::Pour, &[0.0, 1e-5, 2e-5, 0.0]);
        assert_eq!(pour.pour_span(), Some((0.1, 0.2)));
        assert_eq!(pour.latch_time(), None);
        // Latched at the start (1), opened, latched again at 0.3 s.
        let cabinet = trace(TaskKind::Cabinet, &[1.0, 0.0, 0.0, 1.0]);
        assert_eq!(cabinet.latch_time(), Some(3.0 * 0.1));
        assert_eq!(cabinet.pour_span(), None, "a latched door is not a flow");
        assert_eq!(trace(TaskKind::Cabinet, &[1.0, 1.0]).latch_time(), None);
    }
}
