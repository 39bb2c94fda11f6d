//! One episode: a world, a controller, the 10 Hz loop between them, and what a dataset keeps.

use crate::controller::{Controller, ControllerKind};
use crate::task::{Outcome, TaskKind};
use crate::world::{EpisodeSpec, Observation, StepAudio, World, CONTROL_HZ};

/// Longest episode (s) before the controller is cut off.
pub fn max_duration_s(task: TaskKind) -> f64 {
    match task {
        TaskKind::Pour => 60.0,
        TaskKind::Cabinet => 30.0,
    }
}

/// Time simulated after the controller finishes, before the outcome is measured (s): liquid in
/// flight lands, an unlatched door drifts open.
pub const SETTLE_S: f64 = 1.5;

/// One recorded control step.
#[derive(Debug, Clone)]
pub struct StepRecord {
    pub state: [f32; 10],
    pub action: [f32; 10],
    pub point_cloud: Vec<[f32; 3]>,
    pub audio: StepAudio,
    /// The decisive privileged state at this step (air column m, or door angle rad).
    pub trace: f64,
}

/// The result of an episode.
#[derive(Debug, Clone)]
pub struct EpisodeResult {
    pub spec: EpisodeSpec,
    pub controller: ControllerKind,
    pub outcome: Outcome,
    /// Control steps run.
    pub n_steps: usize,
    /// The steps, when recorded.
    pub steps: Vec<StepRecord>,
}

/// Runs `controller` on a fresh world for `spec`; `record` keeps every step (clouds included).
/// Without recording, clouds are still rendered because controllers may look at them.
pub fn run_episode(
    spec: EpisodeSpec,
    kind: ControllerKind,
    n_points: usize,
    record: bool,
) -> EpisodeResult {
    let mut controller = kind.build(spec.task, spec.seed);
    let mut world = World::new(spec, n_points);
    let steps = run_loop(&mut world, controller.as_mut(), record);
    EpisodeResult {
        spec,
        controller: kind,
        outcome: world.outcome(),
        n_steps: steps.1,
        steps: steps.0,
    }
}

/// The control loop on an existing world; returns the recorded steps and the step count.
pub fn run_loop(
    world: &mut World,
    controller: &mut dyn Controller,
    record: bool,
) -> (Vec<StepRecord>, usize) {
    let dt = 1.0 / CONTROL_HZ as f64;
    let max_steps = (max_duration_s(world.spec().task) * CONTROL_HZ as f64) as usize;
    let mut steps = Vec::new();
    let mut n = 0;
    while n < max_steps && !controller.done() {
        let obs: Observation = world.observe(n);
        let privileged = world.privileged();
        let action = controller.act(&obs, &privileged);
        let trace = world.trace_value();
        tracing::debug!(step = n, trace, "episode");
        world.set_target(action);
        if record {
            steps.push(StepRecord {
                state: obs.state,
                action: action.to_vec10(),
                point_cloud: obs.point_cloud,
                audio: obs.audio,
                trace,
            });
        }
        world.step(dt);
        n += 1;
    }
    world.step(SETTLE_S);
    (steps, n)
}
