//! A learned policy in closed loop through the host's own controller, in virtual time: the
//! fast mode of `avp-hil eval`.
//!
//! Every 1 ms tick of the simulated world feeds [`avp_host::run::Controller`] exactly what
//! `avp run` would receive at the robot — the edge's feature frames (every 10 ms, arriving at
//! the end of their hop, stamped as the edge stamps them with their first sample), point clouds (every [`CLOUD_PERIOD_MS`] ms) and the measured robot
//! state — and the controller's jerk-limited setpoint becomes the simulated arm's target.
//! Inference requests are answered `latency` of virtual time after they are made, so the
//! stale-action logic, the 10 Hz receding horizon, Ruckig smoothing and every safety check run
//! as deployed, while the episode stays deterministic for a seed and runs faster than real
//! time. It is [`crate::loops::episode`]'s closed loop with the host as its [`Setting`]: the episode
//! ends, settles and is scored as in every loop.

use std::time::Instant;

use avp_edge::Features;
use avp_host::edge_link::{FrameRecord, TimedFrame};
use avp_host::motion::Seconds;
use avp_host::run::inference::ActionSource;
use avp_host::run::{
    controller_config, Controller, ControllerStats, Event, RunConfig, Sample, TimedCloud,
    TimedState,
};
use avp_host::safety::Workspace;
use avp_models::policy::Policy;
use avp_protocol::nuc_link::{ErrorFlags, RobotMode};

use crate::actors::policy_actor::PolicyStats;
use crate::error::HilError;
use crate::eval::episode_trace::EpisodeTrace;
use crate::eval::score::Verdict;
use crate::loops::episode::{run_closed_loop, Command, Ending, Setting};
use crate::sim::pose::Pose;
use crate::sim::world::{World, PHYSICS_HZ, TICKS_PER_STEP};

/// Camera period (ms): ~30 Hz, as the D455 streams.
pub const CLOUD_PERIOD_MS: u64 = 33;
/// Host time of the episode's start (s): the primed audio frames before it keep positive times.
const T0_S: f64 = 1.0;

/// How a host-loop episode runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HostLoopSettings {
    /// Virtual time between an inference request and its answer.
    pub latency: Seconds,
    /// Seed of the diffusion noise (chunk k uses `seed + k`).
    pub seed: u64,
    /// When the episode ends.
    pub ending: Ending,
    /// Keep the episode's [`EpisodeTrace`] (for its picture).
    pub trace: bool,
    /// Control periods between inference requests (`[control] replan_every` of `avp run`).
    pub replan_every: usize,
}

/// What one episode did, beyond its outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct HostLoopEpisode {
    /// The outcome after settling.
    pub verdict: Verdict,
    /// Episode time simulated (s), settling excluded.
    pub duration_s: f64,
    /// The time limit ended the episode before its done rule did.
    pub timed_out: bool,
    /// The controller's counters (chunks accepted, refused, late, stale actions …).
    pub controller: ControllerStats,
    /// Chunks computed and wall time in the policy.
    pub policy: PolicyStats,
    /// Setpoints streamed.
    pub setpoints: u64,
    /// Why the robot was held at the end, if it was.
    pub hold: Option<String>,
    /// The trace, when asked for.
    pub trace: Option<EpisodeTrace>,
}

/// The safety box the controller keeps the end effector in for a task: the task's camera
/// workspace grown by 10 cm on every side (the gripper reaches above the scene), never below
/// the table.
pub fn robot_workspace(world: &World) -> Result<Workspace, HilError> {
    let b = world.workspace();
    let (lo, hi) = (b.min.map(f64::from), b.max.map(f64::from));
    let min = [lo[0] - 0.1, lo[1] - 0.1, (lo[2] - 0.1).max(0.0)];
    let max = [hi[0] + 0.1, hi[1] + 0.1, hi[2] + 0.1];
    Workspace::new(min, max).map_err(|e| HilError::Runtime(e.to_string()))
}

/// The controller configuration `avp run` would use with its defaults, for this policy and
/// the task's workspace.
fn config_for(
    policy: &Policy,
    world: &World,
    settings: &HostLoopSettings,
) -> Result<avp_host::run::ControllerConfig, HilError> {
    let run = RunConfig::default();
    let mut cfg = controller_config(
        &run,
        &policy.observation_shape(),
        policy.config().n_action_exec,
    );
    cfg.safety.motion.workspace = robot_workspace(world)?;
    cfg.seed = settings.seed;
    cfg.replan_every = settings
        .replan_every
        .clamp(1, policy.config().n_action_exec.max(1));
    Ok(cfg)
}

/// The measured state as the NUC reports it (a healthy arm, tracking).
pub fn robot_state(t: Seconds, measured: &Pose) -> TimedState {
    TimedState {
        t,
        pose: *measured,
        errors: ErrorFlags::NONE,
        mode: RobotMode::Tracking,
    }
}

/// A front-end frame completed at host time `t_us`, as the host's edge session decodes it:
/// stamped, as the edge stamps it, with its first sample's time (a frame's span earlier).
pub fn audio_sample(f: &Features, t_us: u64) -> Sample {
    Sample::Audio(TimedFrame {
        t_host_us: t_us.saturating_sub(avp_edge::FRAME_US),
        t_rx_us: t_us,
        frame: FrameRecord {
            seq: f.index,
            t_edge_us: f.t_us,
            mel_q: f.mel_q,
            mel_db: f.mel_q.map(avp_edge::quant::dequantise),
            onset_strength: avp_edge::quant::onset_strength_from_u16(f.onset_strength_q),
            onset_us: f.onset_time_us(),
            dsp_epoch: 0,
        },
    })
}

fn micros(t: Seconds) -> u64 {
    (t.0 * 1e6).round().max(0.0) as u64
}

/// An inference answer due at a virtual time: (due, request id, chunk).
type Pending = (Seconds, u64, Result<avp_models::ActionChunk, String>);

/// The host's controller as the closed loop's [`Setting`]: each 1 ms tick it is fed what the
/// sensors deliver, its inference requests are answered `latency` later, and its setpoint is
/// the command.
struct HostSetting<'p> {
    policy: &'p mut Policy,
    ctrl: Controller,
    latency: Seconds,
    pending: Option<Pending>,
    stats: PolicyStats,
    setpoints: u64,
    trace: Option<EpisodeTrace>,
}

/// Host time of episode tick `tick`.
fn tick_time(tick: u64) -> Seconds {
    Seconds(T0_S + tick as f64 * (1.0 / PHYSICS_HZ as f64))
}

impl Setting for HostSetting<'_> {
    fn command_ticks(&self) -> u32 {
        1
    }

    fn command(&mut self, world: &mut World, tick: u64) -> Command {
        let t = tick_time(tick);
        observe_world(&mut self.ctrl, world, t, tick, self.trace.as_mut());
        if let Some(req) = self.ctrl.plan(t) {
            let began = Instant::now();
            let chunk = ActionSource::act(self.policy, &req.observation, req.seed);
            self.stats.inference_s += began.elapsed().as_secs_f64();
            self.stats.chunks += 1;
            if let Err(e) = &chunk {
                self.stats.error.get_or_insert_with(|| e.clone());
            }
            self.pending = Some((t + self.latency, req.id, chunk));
        }
        if self
            .pending
            .as_ref()
            .is_some_and(|(at, _, _)| at.0 <= t.0 + 1e-9)
        {
            if let Some((_, id, chunk)) = self.pending.take() {
                self.ctrl
                    .deliver(t, id, chunk.as_ref().map_err(|e| e.clone()));
            }
        }
        let sp = self.ctrl.step(t);
        self.setpoints += 1;
        let target = sp.pose;
        Command {
            target,
            executed: target,
        }
    }

    fn ran(&mut self, world: &mut World, tick: u64, command: &Command) {
        if !tick.is_multiple_of(u64::from(TICKS_PER_STEP)) {
            return;
        }
        if let Some(tr) = self.trace.as_mut() {
            // What the host measured last; drawing a new measurement would change the episode.
            let measured = world.last_measured_state();
            tr.step(
                tick_time(tick).0 - T0_S,
                &command.target,
                &measured,
                &world.privileged(),
            );
            record_events(tr, self.ctrl.drain_events());
        }
    }
}

/// Runs one episode of `policy` on `world` through the host's controller.
pub fn run_episode(
    policy: &mut Policy,
    world: &mut World,
    settings: &HostLoopSettings,
) -> Result<HostLoopEpisode, HilError> {
    let t0 = Seconds(T0_S);
    let start = world.measured_state();
    let mut ctrl = Controller::new(
        config_for(policy, world, settings)?,
        t0,
        &robot_state(t0, &start),
    )
    .map_err(|e| HilError::Runtime(e.to_string()))?;
    // The frames primed before t = 0 arrived 10 ms apart up to now.
    let primed = world.take_frames();
    let n = primed.len() as u64;
    for (k, f) in primed.iter().enumerate() {
        ctrl.observe(audio_sample(f, micros(t0) - (n - 1 - k as u64) * 10_000));
    }
    let mut trace = settings.trace.then(|| EpisodeTrace::new(&world.spec()));
    if let Some(tr) = trace.as_mut() {
        tr.frames_t0_s = -((n.saturating_sub(1)) as f64) * 0.01;
        tr.frames.extend(primed.iter().map(|f| f.mel_q.to_vec()));
    }
    let mut host = HostSetting {
        policy,
        ctrl,
        latency: settings.latency,
        pending: None,
        stats: PolicyStats::default(),
        setpoints: 0,
        trace,
    };
    let end = run_closed_loop(world, &mut host, settings.ending);
    Ok(HostLoopEpisode {
        verdict: end.verdict,
        duration_s: end.ticks as f64 * (1.0 / PHYSICS_HZ as f64),
        timed_out: end.timed_out,
        controller: *host.ctrl.stats(),
        policy: host.stats,
        setpoints: host.setpoints,
        hold: host.ctrl.hold_reason().map(|h| h.to_string()),
        trace: host.trace,
    })
}

/// The holds and refused chunks among the controller's events.
fn record_events(trace: &mut EpisodeTrace, events: Vec<Event>) {
    for e in events {
        match e {
            Event::Hold { t, reason } => trace.holds.push((t.0 - T0_S, reason.to_string())),
            Event::Chunk(c) => {
                if let Err(why) = c.result {
                    trace.refused.push((c.t_obs.0 - T0_S, why.to_string()));
                }
            }
            _ => {}
        }
    }
}

/// Feeds the controller what the sensors deliver at tick `tick` (host time `t`).
fn observe_world(
    ctrl: &mut Controller,
    world: &mut World,
    t: Seconds,
    tick: u64,
    mut trace: Option<&mut EpisodeTrace>,
) {
    for f in world.take_frames() {
        ctrl.observe(audio_sample(&f, micros(t)));
        if let Some(tr) = trace.as_deref_mut() {
            tr.frames.push(f.mel_q.to_vec());
        }
    }
    if tick.is_multiple_of(CLOUD_PERIOD_MS) {
        ctrl.observe(Sample::Cloud(TimedCloud {
            t,
            points: world.point_cloud(),
        }));
    }
    let measured = world.measured_state();
    ctrl.observe(Sample::Robot(robot_state(t, &measured)));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::policy_eval::fixtures::{pour_spec, tiny_checkpoint};
    use crate::sim::task::TaskKind;
    use crate::sim::world::EpisodeSpec;
    use avp_models::FusionKind;

    fn tiny_policy(dir: &std::path::Path) -> Policy {
        avp_models::set_num_threads(1);
        let ckpt = dir.join("tiny");
        tiny_checkpoint(&ckpt, FusionKind::Hierarchical);
        Policy::load(&ckpt, tch::Device::Cpu).expect("tiny checkpoint loads")
    }

    fn settings(latency_s: f64) -> HostLoopSettings {
        HostLoopSettings {
            latency: Seconds(latency_s),
            seed: 9,
            ending: Ending {
                rule: crate::loops::episode_end::DoneRule::TimeLimit,
                max_s: Some(2.0),
            },
            trace: false,
            replan_every: 1,
        }
    }

    fn episode(policy: &mut Policy, latency_s: f64) -> (HostLoopEpisode, f64) {
        let mut world = World::new(pour_spec(4), policy.config().n_points);
        let ep = run_episode(policy, &mut world, &settings(latency_s)).expect("episode runs");
        (ep, world.trace_value())
    }

    #[test]
    fn the_host_controller_drives_the_simulated_arm_deterministically() {
        let dir = tempfile::tempdir().unwrap();
        let mut policy = tiny_policy(dir.path());
        let (a, trace_a) = episode(&mut policy, 0.0);
        // 2 s at 1 kHz, a chunk at every 10 Hz tick once the sensors have all delivered.
        assert_eq!(a.setpoints, 2000);
        assert!(a.controller.chunks_accepted >= 15, "{:?}", a.controller);
        assert_eq!(a.controller.chunks_rejected, 0, "{:?}", a.controller);
        assert_eq!(a.controller.late_chunks, 0);
        assert!(a.hold.is_none(), "{:?}", a.hold);
        let (b, trace_b) = episode(&mut policy, 0.0);
        assert_eq!(a.controller, b.controller);
        assert_eq!(trace_a, trace_b, "same seed, same episode");
    }

    #[test]
    fn the_safety_box_holds_every_start_with_room_to_push() {
        // Both loops keep the arm in this box. The realtime loop once used the bare camera
        // crop instead, whose edge (x = 0.47 m) is where the closed door's handle starts: a
        // start measured a tenth of a millimetre out was refused, and the push through the
        // gasket was clipped.
        const MARGIN_M: f64 = 0.02;
        for task in [TaskKind::Pour, TaskKind::Cabinet] {
            for seed in 0..50 {
                let spec = EpisodeSpec {
                    task,
                    container: crate::sim::container::ContainerId::I,
                    seed,
                };
                let world = World::new(spec, 16);
                let ws = robot_workspace(&world).unwrap();
                let p = world.robot_pose().position;
                for i in 0..3 {
                    assert!(
                        ws.min()[i] + MARGIN_M <= p[i] && p[i] + MARGIN_M <= ws.max()[i],
                        "{task} seed {seed}: start {p:?} within {MARGIN_M} m of the box {:?}–{:?}",
                        ws.min(),
                        ws.max()
                    );
                }
            }
        }
    }

    #[test]
    fn tracing_an_episode_does_not_change_it() {
        let dir = tempfile::tempdir().unwrap();
        let mut policy = tiny_policy(dir.path());
        let mut run = |trace: bool| {
            let mut world = World::new(pour_spec(4), policy.config().n_points);
            let s = HostLoopSettings {
                trace,
                ..settings(0.0)
            };
            let ep = run_episode(&mut policy, &mut world, &s).expect("episode runs");
            // Where the arm ended, and the sensor noise still to come.
            (ep, world.robot_pose(), world.measured_state())
        };
        let (plain, plain_end, plain_next) = run(false);
        let (traced, traced_end, traced_next) = run(true);
        assert!(traced.trace.is_some_and(|t| !t.steps.is_empty()));
        assert_eq!(plain.controller, traced.controller);
        assert_eq!(
            plain_end, traced_end,
            "the picture shows the table's episode"
        );
        assert_eq!(plain_next, traced_next);
    }

    #[test]
    fn a_slow_policy_in_virtual_time_is_late_and_loses_its_stale_actions() {
        let dir = tempfile::tempdir().unwrap();
        let mut policy = tiny_policy(dir.path());
        let (ep, _) = episode(&mut policy, 0.25);
        let c = ep.controller;
        assert!(c.chunks_accepted >= 4, "{c:?}");
        assert_eq!(c.late_chunks, c.chunks_accepted + c.chunks_rejected);
        // Actions meant for +0, +100 and +200 ms have passed when a 250 ms answer arrives.
        assert!(c.stale_actions >= 3 * c.chunks_accepted, "{c:?}");
        assert!(c.skipped_ticks > 0, "{c:?}");
    }
}
