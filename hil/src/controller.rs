//! Controllers: everything that turns observations into end-effector targets at 10 Hz (the
//! scripted experts, the diagnostic controllers and the learned policy's
//! [`crate::policy_controller::PolicyController`]).

use std::fmt;
use std::str::FromStr;

use crate::pose::Pose;
use crate::task::{Privileged, TaskKind};
use crate::world::Observation;

/// A controller. `privileged` is the simulator's true state: only experts may read it.
pub trait Controller {
    /// A short name for reports.
    fn name(&self) -> &'static str;
    /// The target for the next control step.
    fn act(&mut self, obs: &Observation, privileged: &Privileged) -> Pose;
    /// True once the controller has finished its task.
    fn done(&self) -> bool;
}

/// The scripted controllers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ControllerKind {
    /// Privileged state (true liquid level, door angle): the demonstrator.
    Expert,
    /// No privileged state and no audio: timing, vision and proprioception.
    Blind,
    /// Decides from the audio features alone (plus proprioception to move).
    AudioOnly,
}

impl ControllerKind {
    /// All three, in report order.
    pub const ALL: [ControllerKind; 3] = [
        ControllerKind::Expert,
        ControllerKind::Blind,
        ControllerKind::AudioOnly,
    ];

    /// The name a user types.
    pub fn name(self) -> &'static str {
        match self {
            ControllerKind::Expert => "expert",
            ControllerKind::Blind => "blind",
            ControllerKind::AudioOnly => "audio-only",
        }
    }

    /// A controller of this kind for `task`, randomised by `seed`.
    pub fn build(self, task: TaskKind, seed: u64) -> Box<dyn Controller> {
        use crate::{audio_only, blind, expert};
        match (self, task) {
            (ControllerKind::Expert, TaskKind::Pour) => Box::new(expert::PourExpert::new(seed)),
            (ControllerKind::Expert, TaskKind::Cabinet) => {
                Box::new(expert::CabinetExpert::new(seed))
            }
            (ControllerKind::Blind, TaskKind::Pour) => Box::new(blind::PourBlind::new(seed)),
            (ControllerKind::Blind, TaskKind::Cabinet) => Box::new(blind::CabinetBlind::new(seed)),
            (ControllerKind::AudioOnly, TaskKind::Pour) => {
                Box::new(audio_only::PourAudio::new(seed))
            }
            (ControllerKind::AudioOnly, TaskKind::Cabinet) => {
                Box::new(audio_only::CabinetAudio::new(seed))
            }
        }
    }
}

impl fmt::Display for ControllerKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown controller name.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
#[error("unknown controller `{0}` (expected expert, blind or audio-only)")]
pub struct UnknownController(pub String);

impl FromStr for ControllerKind {
    type Err = UnknownController;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "expert" => Ok(ControllerKind::Expert),
            "blind" => Ok(ControllerKind::Blind),
            "audio-only" | "audio_only" | "audio" => Ok(ControllerKind::AudioOnly),
            _ => Err(UnknownController(s.to_string())),
        }
    }
}

/// Moves `from` towards `to` by at most `max_step` (scalar).
pub fn approach(from: f64, to: f64, max_step: f64) -> f64 {
    from + (to - from).clamp(-max_step, max_step)
}
