//! A learned policy in closed loop through the host's own controller, in virtual time: the
//! fast mode of `avp-hil eval`.
//!
//! Every 1 ms tick of the simulated world feeds [`avp_host::run::Controller`] exactly what
//! `avp run` would receive at the robot — the edge's feature frames (every 10 ms, stamped at
//! the end of their hop), point clouds (every [`CLOUD_PERIOD_MS`] ms) and the measured robot
//! state — and the controller's jerk-limited setpoint becomes the simulated arm's target.
//! Inference requests are answered `latency` of virtual time after they are made, so the
//! stale-action logic, the 10 Hz receding horizon, Ruckig smoothing and every safety check run
//! as deployed, while the episode stays deterministic for a seed and runs faster than real
//! time. [`crate::episode_end`] decides when an episode is over.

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
use avp_protocol::nuc_link::{ControllerMode, ErrorFlags};

use crate::episode::{max_duration_s, SETTLE_S};
use crate::episode_end::{DoneRule, EpisodeEnd};
use crate::episode_trace::EpisodeTrace;
use crate::error::HilError;
use crate::policy_controller::PolicyStats;
use crate::pose::Pose;
use crate::world::{World, PHYSICS_HZ, TICKS_PER_STEP};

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
    /// When the episode ends (besides the task's time limit).
    pub done_rule: DoneRule,
    /// Stop after this many seconds of episode time, if sooner than the task's limit.
    pub max_s: Option<f64>,
    /// Keep the episode's [`EpisodeTrace`] (for its picture).
    pub trace: bool,
    /// Control periods between inference requests (`[control] replan_every` of `avp run`).
    pub replan_every: usize,
}

/// What one episode did, beyond its outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct HostLoopEpisode {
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
    let run = RunConfig::parse("", "eval.toml", std::path::Path::new("."))
        .map_err(|e| HilError::Runtime(e.to_string()))?;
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
fn robot_state(t: Seconds, measured: &Pose) -> TimedState {
    TimedState {
        t,
        pose: *measured,
        errors: ErrorFlags::NONE,
        mode: ControllerMode::Tracking,
    }
}

/// A front-end frame as the host's edge session decodes it, stamped with host time `t_us`.
fn audio_sample(f: &Features, t_us: u64) -> Sample {
    Sample::Audio(TimedFrame {
        t_host_us: t_us,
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

/// Runs one episode of `policy` on `world` through the host's controller.
pub fn run_episode(
    policy: &mut Policy,
    world: &mut World,
    settings: &HostLoopSettings,
) -> Result<HostLoopEpisode, HilError> {
    let dt = 1.0 / PHYSICS_HZ as f64;
    let limit = max_duration_s(world.spec().task).min(settings.max_s.unwrap_or(f64::INFINITY));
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
    let mut end = EpisodeEnd::new(settings.done_rule);
    let mut trace = settings.trace.then(|| EpisodeTrace::new(&world.spec()));
    if let Some(tr) = trace.as_mut() {
        tr.frames_t0_s = -((n.saturating_sub(1)) as f64) * 0.01;
        tr.frames.extend(primed.iter().map(|f| f.mel_q.to_vec()));
    }
    let mut pending: Option<(Seconds, u64, Result<avp_models::ActionChunk, String>)> = None;
    let mut stats = PolicyStats::default();
    let mut setpoints = 0u64;
    let mut tick = 0u64;
    while (tick as f64) * dt < limit && !end.done() {
        let t = Seconds(T0_S + tick as f64 * dt);
        observe_world(&mut ctrl, world, t, tick, trace.as_mut());
        if let Some(req) = ctrl.plan(t) {
            let began = Instant::now();
            let chunk = ActionSource::act(policy, &req.observation, req.seed);
            stats.inference_s += began.elapsed().as_secs_f64();
            stats.chunks += 1;
            if let Err(e) = &chunk {
                stats.error.get_or_insert_with(|| e.clone());
            }
            pending = Some((t + settings.latency, req.id, chunk));
        }
        if pending
            .as_ref()
            .is_some_and(|(at, _, _)| at.0 <= t.0 + 1e-9)
        {
            if let Some((_, id, chunk)) = pending.take() {
                ctrl.deliver(t, id, chunk.as_ref().map_err(|e| e.clone()));
            }
        }
        let sp = ctrl.step(t);
        setpoints += 1;
        let target = sp.pose;
        world.set_target(target);
        world.step(dt);
        if tick.is_multiple_of(u64::from(TICKS_PER_STEP)) {
            end.watch(&target);
            if let Some(tr) = trace.as_mut() {
                let measured = world.measured_state();
                tr.step(t.0 - T0_S, &target, &measured, &world.privileged());
                record_events(tr, ctrl.drain_events());
            }
        }
        tick += 1;
    }
    let duration_s = tick as f64 * dt;
    world.step(SETTLE_S);
    Ok(HostLoopEpisode {
        duration_s,
        timed_out: !end.done(),
        controller: *ctrl.stats(),
        policy: stats,
        setpoints,
        hold: ctrl.hold_reason().map(|h| h.to_string()),
        trace,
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
    use crate::policy_eval::fixtures::{pour_spec, tiny_checkpoint};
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
            done_rule: DoneRule::TimeLimit,
            max_s: Some(2.0),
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
