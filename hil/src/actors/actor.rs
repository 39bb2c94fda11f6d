//! Actors: everything that turns the simulator's observations into end-effector targets at
//! 10 Hz ([`Actor`]): the scripted experts and diagnostic controllers ([`ScriptedActor`], what
//! `--controller` and `--baselines` name) and the learned policy's
//! [`crate::actors::policy_actor::PolicyActor`]. Not the host's runtime core (`avp_host::run::Controller`),
//! which the `--loop host` evaluations run instead.

use std::fmt;
use std::str::FromStr;

use crate::sim::pose::Pose;
use crate::sim::task::{Privileged, TaskKind};
use crate::sim::world::Observation;

/// An actor. `privileged` is the simulator's true state: only experts may read it.
pub trait Actor {
    /// A short name for reports.
    fn name(&self) -> &'static str;
    /// The target for the next control step.
    fn act(&mut self, obs: &Observation, privileged: &Privileged) -> Pose;
    /// True once the actor has finished its task.
    fn done(&self) -> bool;
    /// True once the actor has stopped without finishing it (a policy that failed to answer):
    /// the episode ends there and counts as a failure, never as a finished episode.
    fn gave_up(&self) -> bool {
        false
    }
}

/// The scripted actors (the experts and the diagnostic controllers; `--controller NAME`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ScriptedActor {
    /// Privileged state (true liquid level, door angle): the demonstrator.
    Expert,
    /// No privileged state and no audio: timing, vision and proprioception.
    Blind,
    /// Decides from the audio features alone (plus proprioception to move).
    AudioOnly,
}

impl ScriptedActor {
    /// All three, in report order.
    pub const ALL: [ScriptedActor; 3] = [
        ScriptedActor::Expert,
        ScriptedActor::Blind,
        ScriptedActor::AudioOnly,
    ];

    /// The name a user types.
    pub fn name(self) -> &'static str {
        match self {
            ScriptedActor::Expert => "expert",
            ScriptedActor::Blind => "blind",
            ScriptedActor::AudioOnly => "audio-only",
        }
    }

    /// A controller of this kind for `task`, randomised by `seed`.
    pub fn build(self, task: TaskKind, seed: u64) -> Box<dyn Actor> {
        use crate::{actors::audio_only, actors::blind, actors::expert};
        match (self, task) {
            (ScriptedActor::Expert, TaskKind::Pour) => Box::new(expert::PourExpert::new(seed)),
            (ScriptedActor::Expert, TaskKind::Cabinet) => {
                Box::new(expert::CabinetExpert::new(seed))
            }
            (ScriptedActor::Blind, TaskKind::Pour) => Box::new(blind::PourBlind::new(seed)),
            (ScriptedActor::Blind, TaskKind::Cabinet) => Box::new(blind::CabinetBlind::new(seed)),
            (ScriptedActor::AudioOnly, TaskKind::Pour) => {
                Box::new(audio_only::PourAudio::new(seed))
            }
            (ScriptedActor::AudioOnly, TaskKind::Cabinet) => {
                Box::new(audio_only::CabinetAudio::new(seed))
            }
        }
    }
}

impl fmt::Display for ScriptedActor {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown controller name.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
#[error("unknown controller `{0}` (expected expert, blind or audio-only)")]
pub struct UnknownScriptedActor(pub String);

impl FromStr for ScriptedActor {
    type Err = UnknownScriptedActor;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "expert" => Ok(ScriptedActor::Expert),
            "blind" => Ok(ScriptedActor::Blind),
            "audio-only" | "audio_only" | "audio" => Ok(ScriptedActor::AudioOnly),
            _ => Err(UnknownScriptedActor(s.to_string())),
        }
    }
}

/// Moves `from` towards `to` by at most `max_step` (scalar).
pub fn approach(from: f64, to: f64, max_step: f64) -> f64 {
    from + (to - from).clamp(-max_step, max_step)
}
