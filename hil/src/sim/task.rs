//! What a simulated task is: physics coupled to the robot at 1 kHz, its sound, what the camera
//! sees, the privileged state that experts read, and its outcome metric.

use std::fmt;
use std::str::FromStr;

use avp_host::point_cloud::WorkspaceBox;

use crate::sim::cabinet::{CabinetOutcome, CabinetState};
use crate::sim::camera::Shape;
use crate::sim::pose::Pose;
use crate::sim::pouring::{PourOutcome, PourState};
use crate::sim::robot::Robot;

/// The two tasks of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TaskKind {
    Pour,
    Cabinet,
}

impl TaskKind {
    /// The name a user types and datasets record.
    pub fn name(self) -> &'static str {
        match self {
            TaskKind::Pour => "pour",
            TaskKind::Cabinet => "cabinet",
        }
    }
}

impl fmt::Display for TaskKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown task name.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
#[error("unknown task `{0}` (expected pour or cabinet)")]
pub struct UnknownTask(pub String);

impl FromStr for TaskKind {
    type Err = UnknownTask;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "pour" | "pouring" => Ok(TaskKind::Pour),
            "cabinet" => Ok(TaskKind::Cabinet),
            _ => Err(UnknownTask(s.to_string())),
        }
    }
}

/// The state a scripted expert may read (and nothing else may).
#[derive(Debug, Clone, Copy)]
pub enum Privileged {
    Pour(PourState),
    Cabinet(CabinetState),
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Outcome {
    Pour(PourOutcome),
    Cabinet(CabinetOutcome),
}

impl Outcome {
    /// The metric stored in datasets (lower is better): pouring, the final air column in m;
    /// cabinet, the score S (d_slide and d_disp in cm, θ_rot in degrees).
    pub fn metric(&self) -> f64 {
        match self {
            Outcome::Pour(p) => p.air_column_m,
            Outcome::Cabinet(c) => c.score,
        }
    }

    /// The metric as printed: pouring in cm, cabinet as S.
    pub fn metric_printed(&self) -> f64 {
        match self {
            Outcome::Pour(p) => p.air_column_m * 100.0,
            Outcome::Cabinet(c) => c.score,
        }
    }

    /// True when the task's state is a failure (liquid spilled; the door never opened or left
    /// unlatched). A time-out is judged by [`crate::eval::score::Verdict`].
    pub fn failed(&self) -> bool {
        match self {
            Outcome::Pour(p) => p.spilled,
            Outcome::Cabinet(c) => !c.latched || c.max_opening_rad < crate::eval::score::OPENED_RAD,
        }
    }
}

/// A simulated task. `tick` runs after the robot's own tracking step, at 1 kHz.
pub trait Task: Send {
    /// Which task.
    fn kind(&self) -> TaskKind;
    /// Where the end effector starts.
    fn start_pose(&self) -> Pose;
    /// The box the point clouds are cropped to.
    fn workspace(&self) -> WorkspaceBox;
    /// Advances the task's physics by `dt`, coupling it to the robot (a grasped handle holds
    /// the end effector).
    fn tick(&mut self, robot: &mut Robot, dt: f64);
    /// The sound of the last tick: `out.len()` samples at 16 kHz, full scale ±1.
    fn sound(&mut self, robot: &Robot, out: &mut [f32]);
    /// The solids the camera can see, for the robot's current pose.
    fn scene(&self, robot: &Robot, shapes: &mut Vec<Shape>);
    /// The privileged state.
    fn privileged(&self) -> Privileged;
    /// The outcome if the episode ended now.
    fn outcome(&self) -> Outcome;
    /// A one-line trace of the decisive state (air column or door angle, SI units).
    fn trace_value(&self) -> f64;
}
