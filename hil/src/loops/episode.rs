//! One episode: a world, a controller, the closed loop between them, and what a dataset keeps.
//!
//! Every closed loop of the bench runs its episodes by the same rules, kept here: the task's
//! time limit ([`max_duration_s`], or a sooner one), [`crate::loops::episode_end`]'s rule watching the
//! commanded pose at 10 Hz, [`SETTLE_S`] of settling, then the [`Verdict`] ([`Episode`]). What
//! differs between the loops is how the controller is reached, a [`Setting`]:
//!
//! - [`Direct`]: an [`Actor`](crate::actors::actor::Actor)'s 10 Hz targets straight into the world, which waits for it
//!   (no smoothing, no latency): datasets, scripted baselines, `avp-hil eval --loop direct`.
//! - `host_loop`'s: the host's own `run::Controller` fed the world's sensors every 1 ms tick, its
//!   setpoints the world's target, inference answered after a virtual latency
//!   (`avp-hil eval --loop host`).
//!
//! [`run_closed_loop`] runs both in virtual time. `avp-hil eval --realtime`
//! ([`crate::loops::realtime`]) cannot: `avp run` is a separate process and the wall clock paces the
//! world, so it keeps its own loop and judges its episodes with an [`Episode`].

use crate::actors::actor::{Actor, ScriptedActor};
use crate::data::injection::Injector;
use crate::eval::score::Verdict;
use crate::loops::episode_end::{DoneRule, EpisodeEnd};
use crate::sim::pose::Pose;
use crate::sim::task::{Privileged, TaskKind};
use crate::sim::world::{EpisodeSpec, Observation, StepAudio, World, PHYSICS_HZ, TICKS_PER_STEP};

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

/// When an episode ends besides its controller finishing: the done rule, and a time limit
/// sooner than the task's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ending {
    /// The rule watching the commanded pose.
    pub rule: DoneRule,
    /// Stop after this many seconds of episode time, if sooner than the task's limit.
    pub max_s: Option<f64>,
}

impl Ending {
    /// A learned policy's episode of `task`: the task's rule and time limit.
    pub fn for_task(task: TaskKind) -> Self {
        Self {
            rule: DoneRule::for_task(task),
            max_s: None,
        }
    }

    /// Only the task's time limit (a scripted controller says itself when it is done).
    pub fn time_limit() -> Self {
        Self {
            rule: DoneRule::TimeLimit,
            max_s: None,
        }
    }
}

/// How an episode ends, in every loop: out of time, or done by its rule; then settled and
/// scored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Episode {
    limit_s: f64,
    end: EpisodeEnd,
}

impl Episode {
    /// An episode of `task` ending as `ending` says.
    pub fn new(task: TaskKind, ending: Ending) -> Self {
        Self {
            limit_s: max_duration_s(task).min(ending.max_s.unwrap_or(f64::INFINITY)),
            end: EpisodeEnd::new(ending.rule),
        }
    }

    /// The time limit (s).
    pub fn limit_s(&self) -> f64 {
        self.limit_s
    }

    /// Whether `t_s` seconds of episode time reach the limit.
    pub fn out_of_time(&self, t_s: f64) -> bool {
        t_s >= self.limit_s
    }

    /// Takes the commanded pose of the next control step (10 Hz); true once the rule says done.
    pub fn watch(&mut self, commanded: &Pose) -> bool {
        self.end.watch(commanded)
    }

    /// Whether the rule has said done.
    pub fn done(&self) -> bool {
        self.end.done()
    }

    /// Lets the world settle for [`SETTLE_S`] and scores it; the episode timed out unless its
    /// rule, or its controller (`controller_ended`), ended it.
    pub fn finish(&self, world: &mut World, controller_ended: bool) -> Verdict {
        world.step(SETTLE_S);
        Verdict::new(world.outcome(), !(self.done() || controller_ended))
    }
}

/// What a [`Setting`] commands for the next ticks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// The controller's target: what the done rule watches.
    pub target: Pose,
    /// What the robot is told (the target, or the target perturbed by an [`Injector`]).
    pub executed: Pose,
}

/// How a closed loop reaches its controller (see the module documentation).
pub trait Setting {
    /// Physics ticks each command lasts: [`TICKS_PER_STEP`] for 10 Hz targets, 1 for 1 kHz
    /// setpoints. An episode stops at the end of the command in which it ended.
    fn command_ticks(&self) -> u32;
    /// The command from episode tick `tick` on (the world is at that tick).
    fn command(&mut self, world: &mut World, tick: u64) -> Command;
    /// After the world has run the command that began at `tick`.
    fn ran(&mut self, _world: &mut World, _tick: u64, _command: &Command) {}
    /// Whether the controller has finished its task and so ended the episode (a scripted
    /// controller's last phase).
    fn finished(&self) -> bool {
        false
    }
    /// Whether it ended the episode by giving up (a policy failed): scored as cut off.
    fn gave_up(&self) -> bool {
        false
    }
}

/// What [`run_closed_loop`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopEnd {
    /// Physics ticks run, settling excluded.
    pub ticks: u64,
    /// The episode was cut off: the time limit stopped it, or its actor gave up, before its
    /// rule or its actor ended it.
    pub timed_out: bool,
    /// The outcome after settling.
    pub verdict: Verdict,
}

/// The closed loop in virtual time: commands from `setting` until the episode ends (out of
/// time, done by its rule watching each control step's first command, or ended by the
/// controller), then settling and the verdict.
pub fn run_closed_loop(world: &mut World, setting: &mut dyn Setting, ending: Ending) -> LoopEnd {
    let mut episode = Episode::new(world.spec().task, ending);
    let dt = 1.0 / PHYSICS_HZ as f64;
    let per_command = u64::from(setting.command_ticks().max(1));
    let mut tick = 0u64;
    while !(episode.out_of_time(tick as f64 * dt)
        || episode.done()
        || setting.finished()
        || setting.gave_up())
    {
        let command = setting.command(world, tick);
        world.set_target(command.executed);
        world.step(per_command as f64 / PHYSICS_HZ as f64);
        if tick.is_multiple_of(u64::from(TICKS_PER_STEP)) {
            episode.watch(&command.target);
        }
        setting.ran(world, tick, &command);
        tick += per_command;
    }
    // An actor that gave up ended the loop but not its task: cut off, like a time-out.
    let finished = setting.finished();
    LoopEnd {
        ticks: tick,
        timed_out: !(episode.done() || finished),
        verdict: episode.finish(world, finished),
    }
}

/// The direct setting: an [`Actor`](crate::actors::actor::Actor)'s target each 10 Hz step, straight into the world;
/// an `injector` perturbs what the robot is told (the record keeps the controller's clean
/// action).
pub struct Direct<'a> {
    controller: &'a mut dyn Actor,
    injector: Option<&'a mut Injector>,
    learner: Option<Learner<'a>>,
    record: bool,
    steps: Vec<StepRecord>,
}

impl<'a> Direct<'a> {
    /// `controller` in the loop; `record` keeps every step.
    pub fn new(
        controller: &'a mut dyn Actor,
        record: bool,
        injector: Option<&'a mut Injector>,
    ) -> Self {
        Self {
            controller,
            injector,
            learner: None,
            record,
            steps: Vec::new(),
        }
    }

    /// The same loop with `learner` acting while the controller only labels ([`Learner`]).
    pub fn with_learner(mut self, learner: &'a mut dyn Actor) -> Self {
        self.learner = Some(Learner::new(learner));
        self
    }

    /// The first steps the learner acted in (0 without one).
    pub fn learner_steps(&self) -> usize {
        self.learner.as_ref().map_or(0, |l| l.steps)
    }
}

/// How far a learner's target may stray from the controller's label before the controller
/// takes over: position (m), and closure (0 open … 1 closed). The cabinet expert's fast arc
/// step is 0.9–1.4 cm at the handle (20–30°/s on a 0.27 m door), so a learner a step behind or
/// ahead stays under 2 cm, one going the other way at speed (1.9–2.8 cm) mostly does not, and
/// letting go never stays under 0.2 of closure for long. 5 cm let the learner lead the
/// arm where the expert could not recover (40 of 100 DAgger episodes failed) and trained a
/// worse policy (`assets/policy/cabinet_small/README.md`).
pub const TAKEOVER_M: f64 = 0.02;
pub const TAKEOVER_CLOSURE: f64 = 0.2;

/// DAgger's learner in a [`Direct`] loop (Ross et al., AISTATS 2011, with the expert gating
/// of HG-DAgger, Kelly et al., ICRA 2019): the learner acts and the controller, an expert,
/// only labels, until the learner's target strays from the label by more than
/// [`TAKEOVER_M`] or [`TAKEOVER_CLOSURE`] (or the learner gives up); from that step on the
/// expert acts too. The record keeps the expert's label at every step, so the states the
/// learner led the robot into are labelled with what the expert would do there, and the rest
/// of the episode shows the recovery.
struct Learner<'a> {
    actor: &'a mut dyn Actor,
    /// Steps it acted in, from the first.
    steps: usize,
    took_over: bool,
}

impl<'a> Learner<'a> {
    fn new(actor: &'a mut dyn Actor) -> Self {
        Self {
            actor,
            steps: 0,
            took_over: false,
        }
    }

    /// The target to execute this step: the learner's while it agrees with `label`.
    fn act(&mut self, obs: &Observation, privileged: &Privileged, label: &Pose) -> Pose {
        if self.took_over {
            return *label;
        }
        let own = self.actor.act(obs, privileged);
        if self.actor.gave_up() || strays(&own, label) {
            self.took_over = true;
            return *label;
        }
        self.steps += 1;
        own
    }
}

/// Whether `own` lies farther from `label` than a learner may stray.
fn strays(own: &Pose, label: &Pose) -> bool {
    (own.position - label.position).norm() > TAKEOVER_M
        || (own.closure - label.closure).abs() > TAKEOVER_CLOSURE
}

impl Setting for Direct<'_> {
    fn command_ticks(&self) -> u32 {
        TICKS_PER_STEP
    }

    fn command(&mut self, world: &mut World, tick: u64) -> Command {
        let n = (tick / u64::from(TICKS_PER_STEP)) as usize;
        let obs: Observation = world.observe(n);
        let privileged = world.privileged();
        let action = self.controller.act(&obs, &privileged);
        let trace = world.trace_value();
        tracing::debug!(step = n, trace, "episode");
        let acted = match self.learner.as_mut() {
            Some(learner) => learner.act(&obs, &privileged, &action),
            None => action,
        };
        let executed = self
            .injector
            .as_deref_mut()
            .map_or(acted, |inj| inj.perturb(&acted));
        if self.record {
            self.steps.push(StepRecord {
                state: obs.state,
                action: action.to_vec10(),
                point_cloud: obs.point_cloud,
                audio: obs.audio,
                trace,
            });
        }
        Command {
            target: acted,
            executed,
        }
    }

    fn finished(&self) -> bool {
        self.controller.done()
    }

    fn gave_up(&self) -> bool {
        self.controller.gave_up()
    }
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
    /// The first steps a DAgger learner acted in, the controller only labelling them
    /// ([`run_dagger_episode`]; 0 otherwise).
    pub learner_steps: usize,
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
    run_labelled_episode(spec, kind, n_points, record, noise, None)
}

/// A DAgger episode, recorded: `learner` acts and the expert labels every step, taking over
/// once the learner strays ([`Direct::with_learner`]); `noise` perturbs what the robot is told,
/// as in [`run_noisy_episode`].
pub fn run_dagger_episode(
    spec: EpisodeSpec,
    n_points: usize,
    noise: f64,
    learner: &mut dyn Actor,
) -> EpisodeResult {
    let kind = ScriptedActor::Expert;
    run_labelled_episode(spec, kind, n_points, true, noise, Some(learner))
}

fn run_labelled_episode(
    spec: EpisodeSpec,
    kind: ScriptedActor,
    n_points: usize,
    record: bool,
    noise: f64,
    learner: Option<&mut dyn Actor>,
) -> EpisodeResult {
    let mut controller = kind.build(spec.task, spec.seed);
    let mut world = World::new(spec, n_points);
    let mut injector = Injector::new(noise, spec.task, spec.seed);
    let mut direct = Direct::new(controller.as_mut(), record, Some(&mut injector));
    if let Some(learner) = learner {
        direct = direct.with_learner(learner);
    }
    let ran = run_direct(&mut world, direct, Ending::time_limit());
    EpisodeResult {
        spec,
        controller: kind,
        verdict: ran.verdict,
        n_steps: ran.n_steps,
        steps: ran.steps,
        learner_steps: ran.learner_steps,
    }
}

/// What [`run_loop`] did.
#[derive(Debug, Clone)]
pub struct Ran {
    /// The recorded steps (empty unless recording).
    pub steps: Vec<StepRecord>,
    /// Control steps run.
    pub n_steps: usize,
    /// Cut off: the time limit stopped it, or its actor gave up.
    pub timed_out: bool,
    /// The outcome after [`SETTLE_S`] of settling.
    pub verdict: Verdict,
    /// The first steps a learner acted in ([`Direct::learner_steps`]).
    pub learner_steps: usize,
}

/// The [`Direct`] closed loop on an existing world, ending as `ending` says or when the
/// controller is done, then [`SETTLE_S`] of settling. An `injector` perturbs what the robot is
/// told; the record keeps the controller's clean action.
pub fn run_loop(
    world: &mut World,
    controller: &mut dyn Actor,
    ending: Ending,
    record: bool,
    injector: Option<&mut Injector>,
) -> Ran {
    run_direct(world, Direct::new(controller, record, injector), ending)
}

fn run_direct(world: &mut World, mut direct: Direct<'_>, ending: Ending) -> Ran {
    let end = run_closed_loop(world, &mut direct, ending);
    Ran {
        learner_steps: direct.learner_steps(),
        steps: direct.steps,
        n_steps: (end.ticks / u64::from(TICKS_PER_STEP)) as usize,
        timed_out: end.timed_out,
        verdict: end.verdict,
    }
}
