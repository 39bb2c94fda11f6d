//! A learned policy ([`avp_models::policy::Policy`]) as an [`Actor`]: the fast experimental
//! path for closed-loop evaluation of a checkpoint in the simulator ([`crate::eval::policy_eval`]).
//!
//! Each control step it keeps the observation (the 10-D measured state — and, for a policy that
//! reads it, the target it commanded the step before —, the point cloud and the ten wire frames
//! of the step) and, every `replan_every` steps or when its plan runs out, asks
//! the policy for a chunk from the last N_o steps, cut from that history by
//! [`avp_models::window::ObservationWindow`] exactly as training cuts its windows
//! (`avp_models::train::SequenceSampler`): each step's audio is the T wire frames that end with
//! that step's last frame, dequantised to dB ([`avp_models::audio_encoder::dequantise_db`]), and
//! until the episode has N_o steps (T frames) its first step (frame) is repeated. The chunk's
//! executed actions, from index N_o − 1 (the newest observation's step), are the targets of this
//! and the next steps, 100 ms apart (receding horizon: at most N_a of them before the next
//! chunk).
//!
//! How it differs from the host's controller (`avp run`, and `avp-hil eval`'s host loop built on
//! it): it sets the world's end-effector target directly at 10 Hz — no Ruckig smoothing, no
//! workspace governor or safety supervisor, no edge or NUC wire — and the world waits for the
//! policy, so inference time costs nothing in simulated time. It is a building block for quick
//! experiments, not the deployment path ([`crate::loops::episode::Direct`] runs it).
//!
//! The policy never says it is done: the loop's [`crate::loops::episode::Episode`] decides by
//! [`crate::loops::episode_end`]'s rule. The controller ends an episode only when the policy fails.

use std::time::Instant;

use avp_models::audio_encoder::dequantise_db;
use avp_models::policy::{Observation as PolicyObservation, Policy};
use avp_models::window::{ObservationWindow, StateInput, WindowStep};
use avp_models::ModelError;

use crate::actors::actor::Actor;
use crate::loops::episode::StepRecord;
use crate::sim::pose::{Pose, POSE_DIM};
use crate::sim::task::Privileged;
use crate::sim::world::{Observation, FRAMES_PER_STEP};

/// Settings of a [`PolicyActor`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicySettings {
    /// Steps between chunks (1 = re-plan every step; at most N_a).
    pub replan_every: usize,
    /// Seed of the diffusion noise; chunk k of the episode uses a seed derived from it.
    pub seed: u64,
}

/// What the controller did in an episode.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PolicyStats {
    /// Chunks sampled.
    pub chunks: usize,
    /// Wall time spent in the policy (s).
    pub inference_s: f64,
    /// The first inference error, after which the controller held its last target and stopped.
    pub error: Option<String>,
}

/// One observation step as the policy sees it.
struct Step {
    /// The measured pose, and for a policy that reads it the pose commanded the step before.
    state: Vec<f32>,
    cloud: Vec<f32>,
}

/// A learned policy driving the simulated robot (see the module documentation).
pub struct PolicyActor<'p> {
    policy: &'p Policy,
    window: ObservationWindow,
    state_input: StateInput,
    settings: PolicySettings,
    steps: Vec<Step>,
    /// Every wire frame of the episode, oldest first.
    frames: Vec<[u8; avp_edge::N_MELS]>,
    /// Targets still to run from the current chunk, next first (reversed for `pop`).
    plan: Vec<[f32; POSE_DIM]>,
    since_plan: usize,
    last_target: Option<Pose>,
    /// The policy failed: the controller holds its last target.
    gave_up: bool,
    stats: PolicyStats,
}

impl<'p> PolicyActor<'p> {
    /// A controller for one episode. Errors when the policy's observation shapes are not what
    /// the simulator produces (10-D state, 64 mels, audio windows of whole wire frames).
    pub fn new(policy: &'p Policy, settings: PolicySettings) -> Result<Self, ModelError> {
        let shape = policy.observation_shape();
        let c = policy.config();
        let state_input = c.state_input()?;
        if c.action_dim != POSE_DIM {
            return Err(ModelError::BadConfig(format!(
                "policy has {}-D actions, the simulator's are {POSE_DIM}-D",
                c.action_dim
            )));
        }
        if shape.uses_audio && shape.n_mels != avp_edge::N_MELS {
            return Err(ModelError::BadConfig(format!(
                "policy takes {} mels, the wire carries {}",
                shape.n_mels,
                avp_edge::N_MELS
            )));
        }
        Ok(Self {
            policy,
            window: ObservationWindow::new(shape),
            state_input,
            settings: PolicySettings {
                replan_every: settings.replan_every.clamp(1, c.n_action_exec.max(1)),
                ..settings
            },
            steps: Vec::new(),
            frames: Vec::new(),
            plan: Vec::new(),
            since_plan: 0,
            last_target: None,
            gave_up: false,
            stats: PolicyStats::default(),
        })
    }

    /// What the controller did so far.
    pub fn stats(&self) -> &PolicyStats {
        &self.stats
    }

    /// Appends a simulator observation to the history, with the target commanded the step
    /// before (None at an episode's first step), as [`Actor::act`] does first.
    pub fn push(&mut self, obs: &Observation, commanded: Option<&[f32; POSE_DIM]>) {
        let mut state = Vec::with_capacity(self.state_input.width());
        let commanded = commanded.map(|c| c.as_slice());
        self.state_input.push(&obs.state, commanded, &mut state);
        self.steps.push(Step {
            state,
            cloud: obs.point_cloud.iter().flatten().copied().collect(),
        });
        self.frames.extend_from_slice(&obs.audio.mel_q);
    }

    /// The policy's observation for the newest step of the history (None before the first).
    pub fn policy_observation(&self) -> Option<PolicyObservation> {
        let newest = self.steps.len().checked_sub(1)?;
        let steps = self.window.steps(newest as isize, 0..=newest).map(|j| {
            let step = &self.steps[j];
            WindowStep {
                state: &step.state,
                point_cloud: &step.cloud,
                newest_frame: (j + 1) * FRAMES_PER_STEP - 1,
            }
        });
        Some(
            self.window
                .observation(steps, 0, |f| self.frames[f].map(dequantise_db)),
        )
    }

    /// Samples a chunk and makes its executed actions the plan.
    fn replan(&mut self) -> Result<(), ModelError> {
        let Some(obs) = self.policy_observation() else {
            return Ok(());
        };
        let seed = crate::loops::parallel::episode_seed(self.settings.seed, self.steps.len());
        let t = Instant::now();
        let chunk = self.policy.act(&obs, seed)?;
        self.stats.inference_s += t.elapsed().as_secs_f64();
        self.stats.chunks += 1;
        let take = self.settings.replan_every.min(chunk.n_exec);
        self.plan = chunk
            .executed()
            .take(take)
            .filter_map(|a| <[f32; POSE_DIM]>::try_from(a).ok())
            .collect();
        self.plan.reverse();
        self.since_plan = 0;
        Ok(())
    }
}

impl Actor for PolicyActor<'_> {
    fn name(&self) -> &'static str {
        "policy"
    }

    fn act(&mut self, obs: &Observation, _privileged: &Privileged) -> Pose {
        let commanded = self.last_target.map(|p| p.to_vec10());
        self.push(obs, commanded.as_ref());
        let hold = self
            .last_target
            .unwrap_or_else(|| Pose::from_vec10(&obs.state));
        if self.gave_up {
            return hold;
        }
        let expected = self.window.shape().n_points;
        if obs.point_cloud.len() != expected {
            self.stats.error = Some(format!(
                "the simulator's clouds have {} points, the policy takes {expected}",
                obs.point_cloud.len()
            ));
            self.gave_up = true;
            return hold;
        }
        if self.plan.is_empty() || self.since_plan >= self.settings.replan_every {
            if let Err(e) = self.replan() {
                tracing::warn!(error = %e, step = obs.step, "policy failed; holding");
                self.stats.error = Some(e.to_string());
                self.gave_up = true;
                return hold;
            }
        }
        let Some(action) = self.plan.pop() else {
            self.gave_up = true;
            return hold;
        };
        self.since_plan += 1;
        let target = Pose::from_vec10(&action);
        self.last_target = Some(target);
        target
    }

    /// A policy never finishes its task by itself (the episode's rule decides).
    fn done(&self) -> bool {
        false
    }

    fn gave_up(&self) -> bool {
        self.gave_up
    }
}

/// The policy's observation after each step of a recorded episode, exactly as a
/// [`PolicyActor`] with `settings` builds them while acting (the probe and Table IV read
/// embeddings along recorded episodes through it).
pub fn replay_observations(
    policy: &Policy,
    settings: PolicySettings,
    steps: &[StepRecord],
) -> Result<Vec<PolicyObservation>, ModelError> {
    let mut actor = PolicyActor::new(policy, settings)?;
    let mut out = Vec::with_capacity(steps.len());
    for (k, s) in steps.iter().enumerate() {
        let commanded = k.checked_sub(1).map(|j| &steps[j].action);
        actor.push(
            &Observation {
                step: k,
                time_s: k as f64 / f64::from(crate::sim::world::CONTROL_HZ),
                state: s.state,
                point_cloud: s.point_cloud.clone(),
                audio: s.audio,
            },
            commanded,
        );
        // After a push the history has a newest step, so there is an observation.
        out.extend(actor.policy_observation());
    }
    Ok(out)
}
