//! One episode: a world, a controller, the 10 Hz loop between them, and what a dataset keeps.

use crate::actor::{Actor, ScriptedActor};
use crate::injection::Injector;
use crate::score::Verdict;
use crate::task::TaskKind;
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

/// The seed of a learned policy's diffusion noise in an episode, the same in every loop
/// (direct, host, realtime). Kept below 2⁶³: `avp run` reads it from TOML, whose integers are
/// signed 64-bit.
pub fn noise_seed(spec: &EpisodeSpec) -> u64 {
    (spec.seed ^ 0x005E_ED0F_D1FF) >> 1
}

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
    pub controller: ScriptedActor,
    pub verdict: Verdict,
    /// Control steps run.
    pub n_steps: usize,
    /// The steps, when recorded.
    pub steps: Vec<StepRecord>,
}

/// Runs `controller` on a fresh world for `spec`; `record` keeps every step (clouds included).
/// Without recording, clouds are still rendered because controllers may look at them.
pub fn run_episode(
    spec: EpisodeSpec,
    kind: ScriptedActor,
    n_points: usize,
    record: bool,
) -> EpisodeResult {
    run_noisy_episode(spec, kind, n_points, record, 0.0)
}

/// [`run_episode`] with the controller's targets perturbed at `noise` level on their way to
/// the robot ([`Injector`]); recorded actions stay the controller's own.
pub fn run_noisy_episode(
    spec: EpisodeSpec,
    kind: ScriptedActor,
    n_points: usize,
    record: bool,
    noise: f64,
) -> EpisodeResult {
    let mut controller = kind.build(spec.task, spec.seed);
    let mut world = World::new(spec, n_points);
    let mut injector = Injector::new(noise, spec.task, spec.seed);
    let ran = run_loop(&mut world, controller.as_mut(), record, Some(&mut injector));
    EpisodeResult {
        spec,
        controller: kind,
        verdict: Verdict::new(world.outcome(), ran.timed_out),
        n_steps: ran.n_steps,
        steps: ran.steps,
    }
}

/// What [`run_loop`] did.
#[derive(Debug, Clone)]
pub struct Ran {
    /// The recorded steps (empty unless recording).
    pub steps: Vec<StepRecord>,
    /// Control steps run.
    pub n_steps: usize,
    /// The time limit stopped a controller that had not finished.
    pub timed_out: bool,
}

/// The control loop on an existing world, then [`SETTLE_S`] of settling. An `injector`
/// perturbs what the robot is told; the record keeps the controller's clean action.
pub fn run_loop(
    world: &mut World,
    controller: &mut dyn Actor,
    record: bool,
    mut injector: Option<&mut Injector>,
) -> Ran {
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
        let executed = injector
            .as_deref_mut()
            .map_or(action, |inj| inj.perturb(&action));
        world.set_target(executed);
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
    Ran {
        steps,
        n_steps: n,
        timed_out: !controller.done(),
    }
}
