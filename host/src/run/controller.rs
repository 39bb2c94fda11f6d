//! The controller core: sensor samples in, inference requests out at 10 Hz, chunks in,
//! setpoints out at the streaming rate. Time is always passed in; nothing here reads a clock,
//! sleeps or spawns, so the real-time runner ([`super::runner`]) and the bench's virtual-time
//! evaluation drive the very same code.

use avp_models::policy::{ActionChunk, Observation};
use avp_protocol::nuc_link::{ErrorFlags, RobotMode};

use super::observation::{History, NotReady, ObservationLayout, Sample, TimedState};
use crate::motion::{Action, ChunkReport, MotionMode, Seconds, Setpoint, TimedActions, ACTION_DIM};
use crate::safety::{ChunkError, HoldReason, SafetyConfig, Sensor, StopHandle, Supervisor};

/// How the controller runs. Fixed for its life.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerConfig {
    /// Limits, workspace, action bounds, streaming rate, watchdog ages; its
    /// `motion.executed_actions` must be the policy's N_a.
    pub safety: SafetyConfig,
    /// What an observation is made of (from the policy).
    pub layout: ObservationLayout,
    /// An inference whose chunk arrives more than this after its observation time is late
    /// (logged and counted; its actions keep their times, so more of them are stale).
    pub inference_budget: Seconds,
    /// Seed of the first chunk's noise; chunk k uses `seed + k`.
    pub seed: u64,
    /// Ticks from one inference request to the next (1: every tick; at most N_a).
    pub replan_every: usize,
}

/// Why a controller cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    /// The smoother refused its configuration or the starting pose.
    #[error(transparent)]
    Smoother(#[from] crate::motion::SmootherError),
}

/// One inference to run: the observation for `t_obs`.
#[derive(Debug, Clone, PartialEq)]
pub struct InferenceRequest {
    /// Request number (0, 1, …).
    pub id: u64,
    /// The host time the observation is for; action k of the executed part is meant for
    /// `t_obs + k · 100 ms`.
    pub t_obs: Seconds,
    /// Noise seed for this chunk.
    pub seed: u64,
    /// The N_o-step observation.
    pub observation: Observation,
}

/// Why a chunk did not become the plan.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Rejection {
    /// The policy failed (or returned non-finite values).
    #[error("policy failed: {0}")]
    Policy(String),
    /// The chunk does not fit the controller (action width, or N_a other than the
    /// smoother's `executed_actions`).
    #[error("chunk shape: {0}")]
    Shape(String),
    /// The safety layer refused it (invalid action, all stale, holding).
    #[error(transparent)]
    Safety(#[from] ChunkError),
    /// The answer is for a request that is no longer awaited.
    #[error("answer to request {0}, which is not in flight")]
    Unexpected(u64),
}

/// What became of one chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkOutcome {
    /// The request it answers.
    pub id: u64,
    /// Its observation time.
    pub t_obs: Seconds,
    /// Arrival time minus observation time.
    pub latency: Seconds,
    /// Latency above the budget.
    pub late: bool,
    /// The executed actions (with the one after them, if any), as stamped.
    pub actions: TimedActions,
    /// What the smoother did with it, or why it was refused.
    pub result: Result<ChunkReport, Rejection>,
}

/// Something the run log should show.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A chunk arrived.
    Chunk(ChunkOutcome),
    /// The robot started holding, and why.
    Hold {
        /// When.
        t: Seconds,
        /// Why.
        reason: HoldReason,
    },
    /// The hold cleared.
    Resume {
        /// When.
        t: Seconds,
    },
    /// Control ticks passed while an inference was in flight (the loop runs at the
    /// inference's pace, never faster than 10 Hz).
    SkippedTicks {
        /// When noticed.
        t: Seconds,
        /// How many.
        ticks: u64,
    },
    /// An observation could not be built (reported when it changes).
    NotReady {
        /// When.
        t: Seconds,
        /// What is missing.
        missing: NotReady,
    },
    /// The NUC refused our setpoint after its own hold; the plan restarts at the measured pose.
    ReAnchored {
        /// When.
        t: Seconds,
    },
    /// The edge's DSP changed: the audio history restarted with the frame that arrived at `t`.
    AudioRestarted {
        /// When.
        t: Seconds,
    },
}

/// Counters over the controller's life.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ControllerStats {
    /// Inference requests issued.
    pub requests: u64,
    /// Chunks that became the plan.
    pub chunks_accepted: u64,
    /// Chunks refused (policy failure, invalid output, all stale, holding).
    pub chunks_rejected: u64,
    /// Chunks later than the budget.
    pub late_chunks: u64,
    /// Executed actions dropped because their time had passed on arrival.
    pub stale_actions: u64,
    /// Control ticks skipped while an inference was in flight.
    pub skipped_ticks: u64,
    /// Ticks at which the observation could not be built.
    pub not_ready: u64,
    /// Times the robot started holding.
    pub holds: u64,
    /// Latency of the newest chunk.
    pub last_latency: Seconds,
    /// Largest latency so far.
    pub max_latency: Seconds,
    /// Sum of latencies (for the mean).
    pub latency_sum: f64,
    /// Setpoints produced.
    pub steps: u64,
    /// Point clouds dropped for having the wrong number of points.
    pub bad_clouds: u64,
    /// Re-anchorings after the NUC refused to resume.
    pub re_anchors: u64,
    /// Restarts of the audio history (the edge's DSP changed mid-run).
    pub audio_restarts: u64,
}

impl ControllerStats {
    /// Mean chunk latency.
    pub fn mean_latency(&self) -> Seconds {
        let n = self.chunks_accepted + self.chunks_rejected;
        Seconds(if n == 0 {
            0.0
        } else {
            self.latency_sum / n as f64
        })
    }
}

/// Minimum time between two re-anchorings (the NUC flags every refused setpoint).
const RE_ANCHOR_INTERVAL: Seconds = Seconds(0.5);

/// The controller (see the module doc of [`crate::run`] for how to drive it).
pub struct Controller {
    config: ControllerConfig,
    supervisor: Supervisor,
    history: History,
    stop: StopHandle,
    t0: Seconds,
    /// Index of the next 100 ms tick on the grid from `t0`.
    next_tick: u64,
    /// The first tick at which the next inference may be requested.
    next_request_tick: u64,
    in_flight: Option<(u64, Seconds)>,
    next_id: u64,
    last_step: Seconds,
    last_fed: [Option<Seconds>; 3],
    last_hold: Option<HoldReason>,
    last_not_ready: Option<NotReady>,
    last_re_anchor: Option<Seconds>,
    events: Vec<Event>,
    stats: ControllerStats,
}

impl Controller {
    /// A controller at rest at the measured `start` state at time `t0`; the first tick is at
    /// `t0` and the watchdogs start then.
    pub fn new(
        config: ControllerConfig,
        t0: Seconds,
        start: &TimedState,
    ) -> Result<Self, ControllerError> {
        let supervisor = Supervisor::new(config.safety, t0, start.pose)?;
        Ok(Self {
            config,
            supervisor,
            history: History::new(config.layout),
            stop: StopHandle::default(),
            t0,
            next_tick: 0,
            next_request_tick: 0,
            in_flight: None,
            next_id: 0,
            last_step: t0,
            last_fed: [None; 3],
            last_hold: None,
            last_not_ready: None,
            last_re_anchor: None,
            events: Vec::new(),
            stats: ControllerStats::default(),
        })
    }

    /// The handle that requests a smooth stop (Ctrl-C, `q`, the end of an evaluation).
    pub fn stop_handle(&self) -> StopHandle {
        self.stop.clone()
    }

    /// Takes in one sensor sample (host-time stamped). An audio frame feeds the watchdog at
    /// its arrival: its stamp is the edge's word, its arrival the host's.
    pub fn observe(&mut self, sample: Sample) {
        let t = sample.t();
        let sensor = match &sample {
            Sample::Audio(_) => Sensor::Audio,
            Sample::Cloud(c) => {
                if c.points.len() != self.config.layout.n_points {
                    self.stats.bad_clouds += 1;
                    tracing::warn!(
                        got = c.points.len(),
                        want = self.config.layout.n_points,
                        "point cloud of the wrong size dropped"
                    );
                    return;
                }
                Sensor::PointCloud
            }
            Sample::Robot(s) => {
                self.supervisor.report_robot(s.errors, s.mode);
                self.maybe_re_anchor(s);
                Sensor::RobotState
            }
        };
        let restarts = self.history.audio_restarts();
        self.history.push(sample);
        if self.history.audio_restarts() != restarts {
            self.stats.audio_restarts += 1;
            self.events.push(Event::AudioRestarted { t });
        }
        self.supervisor.feed(sensor, t);
        let slot = &mut self.last_fed[sensor as usize];
        if slot.is_none_or(|last| t.0 > last.0) {
            *slot = Some(t);
        }
    }

    /// The inference to start now, if a 10 Hz tick is due, none is in flight, the robot is not
    /// held and every sensor has delivered. The observation is for `now`, or earlier when the
    /// audio or the robot state has not reached `now` yet (as Diffusion Policy aligns on its
    /// slowest stream), so that every step of it is complete. Ticks lie on a 100 ms grid from
    /// the start; those that pass while an inference is in flight are skipped (counted), and
    /// the next request goes out as soon as the answer is in.
    pub fn plan(&mut self, now: Seconds) -> Option<InferenceRequest> {
        if self.in_flight.is_some() {
            return None;
        }
        // A microsecond of slack so that float rounding never moves a tick to the next cycle.
        let k = ((now.0 - self.t0.0) / self.config.layout.step.0 + 1e-5).floor();
        if k.is_nan() || k < self.next_tick as f64 {
            return None;
        }
        let k = k as u64;
        let skipped = k - self.next_tick;
        if skipped > 0 {
            self.stats.skipped_ticks += skipped;
            self.events.push(Event::SkippedTicks {
                t: now,
                ticks: skipped,
            });
        }
        self.next_tick = k + 1;
        if self.supervisor.hold_reason().is_some() || self.stop.requested().is_some() {
            return None;
        }
        if k < self.next_request_tick {
            return None;
        }
        let t_obs = self.observation_time(now);
        let observation = match self.history.observation(t_obs) {
            Ok(o) => o,
            Err(missing) => {
                self.stats.not_ready += 1;
                if self.last_not_ready != Some(missing) {
                    self.events.push(Event::NotReady { t: now, missing });
                }
                self.last_not_ready = Some(missing);
                return None;
            }
        };
        self.last_not_ready = None;
        self.next_request_tick = k + self.config.replan_every.max(1) as u64;
        let id = self.next_id;
        self.next_id += 1;
        self.in_flight = Some((id, t_obs));
        self.stats.requests += 1;
        Some(InferenceRequest {
            id,
            t_obs,
            seed: self.config.seed.wrapping_add(id),
            observation,
        })
    }

    fn observation_time(&self, now: Seconds) -> Seconds {
        let mut t = now.0;
        if self.config.layout.uses_audio {
            if let Some(a) = self.history.newest_audio() {
                t = t.min(a.0);
            }
        }
        if let Some(s) = self.history.newest_state() {
            t = t.min(s.t.0);
        }
        Seconds(t)
    }

    /// The policy's answer to request `id`, arriving at `now` (or its failure). Executed
    /// action k is stamped `t_obs + k · 100 ms`; those whose time has passed are dropped (the
    /// smoother counts them), never re-timed.
    pub fn deliver(
        &mut self,
        now: Seconds,
        id: u64,
        chunk: Result<&ActionChunk, String>,
    ) -> ChunkOutcome {
        let t_obs = match self.in_flight {
            Some((want, t_obs)) if want == id => t_obs,
            _ => {
                return ChunkOutcome {
                    id,
                    t_obs: now,
                    latency: Seconds(0.0),
                    late: false,
                    actions: TimedActions::default(),
                    result: Err(Rejection::Unexpected(id)),
                }
            }
        };
        self.in_flight = None;
        let latency = now - t_obs;
        let late = latency.0 > self.config.inference_budget.0;
        let (actions, result) = match chunk {
            Err(e) => (TimedActions::default(), Err(Rejection::Policy(e))),
            Ok(chunk) => self.submit(t_obs, chunk),
        };
        let outcome = ChunkOutcome {
            id,
            t_obs,
            latency,
            late,
            actions,
            result,
        };
        self.account(&outcome);
        self.events.push(Event::Chunk(outcome.clone()));
        outcome
    }

    fn submit(
        &mut self,
        t_obs: Seconds,
        chunk: &ActionChunk,
    ) -> (TimedActions, Result<ChunkReport, Rejection>) {
        if chunk.action_dim != ACTION_DIM {
            let why = format!("{}-D actions, expected {ACTION_DIM}", chunk.action_dim);
            return (TimedActions::default(), Err(Rejection::Shape(why)));
        }
        let n_a = self.config.safety.motion.executed_actions;
        if chunk.n_exec != n_a {
            let why = format!("N_a = {} but the smoother executes {n_a}", chunk.n_exec);
            return (TimedActions::default(), Err(Rejection::Shape(why)));
        }
        // The executed actions and one more (it shapes the velocity at the last one).
        let end = (chunk.exec_start + chunk.n_exec + 1).min(chunk.horizon);
        let actions: Vec<Action> = (chunk.exec_start..end)
            .filter_map(|i| chunk.action(i))
            .filter_map(|a| Action::try_from(a).ok())
            .collect();
        let timed = TimedActions::uniform(t_obs, self.config.layout.step, &actions);
        let result = self
            .supervisor
            .submit_chunk(&timed)
            .map_err(Rejection::from);
        if result.is_ok() {
            // What the arm is now told, for a policy that reads its commanded pose.
            self.history.push_commanded(&timed);
        }
        (timed, result)
    }

    fn account(&mut self, o: &ChunkOutcome) {
        let s = &mut self.stats;
        s.last_latency = o.latency;
        s.max_latency = Seconds(s.max_latency.0.max(o.latency.0));
        s.latency_sum += o.latency.0;
        match &o.result {
            Ok(report) => {
                s.chunks_accepted += 1;
                s.stale_actions += report.dropped_stale as u64;
            }
            Err(e) => {
                s.chunks_rejected += 1;
                if let Rejection::Safety(ChunkError::AllStale { dropped }) = e {
                    s.stale_actions += *dropped as u64;
                }
            }
        }
        s.late_chunks += u64::from(o.late);
        let ms = o.latency.0 * 1e3;
        match (&o.result, o.late) {
            (Ok(r), true) => tracing::warn!(
                id = o.id,
                latency_ms = ms,
                dropped_stale = r.dropped_stale,
                "late inference: {ms:.0} ms > budget; {} stale actions dropped, the rest kept their times",
                r.dropped_stale
            ),
            (Err(e), true) => tracing::warn!(id = o.id, latency_ms = ms, "late inference: {ms:.0} ms > budget; chunk refused: {e}"),
            (Err(e), false) => tracing::warn!(id = o.id, latency_ms = ms, "chunk refused: {e}"),
            (Ok(_), false) => tracing::debug!(id = o.id, latency_ms = ms, "chunk accepted"),
        }
    }

    /// The setpoint for `now` after every safety check (call at the streaming rate).
    pub fn step(&mut self, now: Seconds) -> Setpoint {
        if let Some(cause) = self.stop.requested() {
            self.supervisor.stop_handle().request(cause);
        }
        let setpoint = self.supervisor.step(now);
        self.last_step = Seconds(self.last_step.0.max(now.0));
        self.stats.steps += 1;
        let hold = self.supervisor.hold_reason();
        match (self.last_hold.is_some(), hold) {
            (false, Some(reason)) => {
                self.stats.holds += 1;
                self.history.forget_commanded();
                tracing::warn!("robot holds: {reason}");
                self.events.push(Event::Hold { t: now, reason });
            }
            (true, None) => {
                tracing::info!("hold cleared, resuming");
                self.events.push(Event::Resume { t: now });
            }
            _ => {}
        }
        self.last_hold = hold;
        setpoint
    }

    /// The NUC refuses setpoints too far from the pose it holds after its own watchdog (or a
    /// restart): then start over, at rest, at the measured pose.
    fn maybe_re_anchor(&mut self, s: &TimedState) {
        let refused =
            s.errors.contains(ErrorFlags::SETPOINT_REJECTED) && s.mode == RobotMode::Holding;
        let recent = self
            .last_re_anchor
            .is_some_and(|t| self.last_step.0 - t.0 < RE_ANCHOR_INTERVAL.0);
        if !refused || recent {
            return;
        }
        let Ok(mut supervisor) = Supervisor::new(self.config.safety, self.last_step, s.pose) else {
            return;
        };
        for (sensor, t) in crate::safety::Sensor::ALL.iter().zip(self.last_fed) {
            if let Some(t) = t {
                supervisor.feed(*sensor, t);
            }
        }
        if let Some(cause) = self.stop.requested() {
            supervisor.stop_handle().request(cause);
        }
        self.supervisor = supervisor;
        self.history.forget_commanded();
        self.last_re_anchor = Some(self.last_step);
        self.stats.re_anchors += 1;
        tracing::warn!("the NUC refused to resume from its hold: re-anchored at the measured pose");
        self.events.push(Event::ReAnchored { t: self.last_step });
    }

    /// Why the robot is held, as of the last [`Self::step`].
    pub fn hold_reason(&self) -> Option<HoldReason> {
        self.supervisor.hold_reason()
    }

    /// What the smoother is doing.
    pub fn mode(&self) -> MotionMode {
        self.supervisor.smoother().mode()
    }

    /// True once a requested stop has brought the robot to rest.
    pub fn stopped(&self) -> bool {
        self.stop.requested().is_some() && self.mode() == MotionMode::Holding
    }

    /// Whether an inference is in flight.
    pub fn in_flight(&self) -> Option<u64> {
        self.in_flight.map(|(id, _)| id)
    }

    /// The last setpoint.
    pub fn last_setpoint(&self) -> &Setpoint {
        self.supervisor.smoother().last_setpoint()
    }

    /// Events since the last call, oldest first.
    pub fn drain_events(&mut self) -> Vec<Event> {
        std::mem::take(&mut self.events)
    }

    /// Counters so far.
    pub fn stats(&self) -> &ControllerStats {
        &self.stats
    }

    /// The smoother's counters.
    pub fn smoother_stats(&self) -> &crate::motion::SmootherStats {
        self.supervisor.smoother().stats()
    }

    /// The sensor histories.
    pub fn history(&self) -> &History {
        &self.history
    }

    /// Age of each sensor's newest sample at `now` (None before its first).
    pub fn sensor_ages(&self, now: Seconds) -> [Option<Seconds>; 3] {
        self.last_fed.map(|t| t.map(|t| now - t))
    }

    /// The configuration.
    pub fn config(&self) -> &ControllerConfig {
        &self.config
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::{Pose, CONTROL_PERIOD};
    use crate::run::observation::TimedCloud;
    use crate::safety::WatchdogConfig;
    use nalgebra::{UnitQuaternion, Vector3};

    fn start(t: f64) -> TimedState {
        TimedState {
            t: Seconds(t),
            pose: Pose::new(Vector3::new(0.5, 0.0, 0.3), UnitQuaternion::identity(), 0.0),
            errors: ErrorFlags::NONE,
            mode: RobotMode::Tracking,
        }
    }

    fn controller() -> Controller {
        let config = ControllerConfig {
            safety: SafetyConfig {
                watchdog: WatchdogConfig {
                    audio: Seconds(f64::INFINITY),
                    ..Default::default()
                },
                ..Default::default()
            },
            layout: ObservationLayout {
                n_obs: 2,
                audio_frames: 10,
                n_mels: 64,
                n_points: 4,
                uses_audio: false,
                state_input: avp_models::window::StateInput::Measured,
                step: CONTROL_PERIOD,
            },
            inference_budget: Seconds(0.1),
            seed: 7,
            replan_every: 1,
        };
        Controller::new(config, Seconds(0.0), &start(0.0)).unwrap()
    }

    fn chunk(x: f32) -> ActionChunk {
        let a = [x, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0];
        ActionChunk {
            actions: a.repeat(16),
            horizon: 16,
            action_dim: 10,
            exec_start: 1,
            n_exec: 8,
        }
    }

    /// Feeds fresh samples of every sensor at `t` and steps the controller.
    fn feed(c: &mut Controller, t: f64) {
        c.observe(Sample::Robot(start(t)));
        c.observe(Sample::Cloud(TimedCloud {
            t: Seconds(t),
            points: vec![[0.5, 0.0, 0.1]; 4],
        }));
        c.step(Seconds(t));
    }

    #[test]
    fn the_audio_watchdog_goes_by_arrival_not_by_the_edge_stamp() {
        let mut config = *controller().config();
        config.safety.watchdog.audio = Seconds(0.2);
        let mut c = Controller::new(config, Seconds(0.0), &start(0.0)).unwrap();
        // A frame whose stamp claims an hour from now, arriving at 0.1 s.
        c.observe(Sample::Audio(crate::edge_link::TimedFrame {
            t_host_us: 3_600_000_000,
            t_rx_us: 100_000,
            frame: crate::edge_link::FrameRecord {
                seq: 0,
                t_edge_us: 0,
                mel_q: [0; 64],
                mel_db: [0.0; 64],
                onset_strength: 0.0,
                onset_us: None,
                dsp_epoch: 0,
            },
        }));
        feed(&mut c, 0.25);
        assert!(c.hold_reason().is_none());
        feed(&mut c, 0.31);
        assert!(matches!(
            c.hold_reason(),
            Some(HoldReason::Stale {
                sensor: Sensor::Audio,
                ..
            })
        ));
    }

    #[test]
    fn ticks_at_10_hz_and_one_request_at_a_time() {
        let mut c = controller();
        let mut requests = Vec::new();
        for ms in 0..=350 {
            let t = f64::from(ms) * 1e-3;
            feed(&mut c, t);
            if let Some(r) = c.plan(Seconds(t)) {
                requests.push(r.t_obs.0);
                let id = r.id;
                c.deliver(Seconds(t + 0.02), id, Ok(&chunk(0.5)));
            }
        }
        let want = [0.0, 0.1, 0.2, 0.3];
        assert_eq!(requests.len(), 4);
        for (got, want) in requests.iter().zip(want) {
            assert!((got - want).abs() < 1e-9, "{got} vs {want}");
        }
        assert_eq!(c.stats().chunks_accepted, 4);
        assert_eq!(c.stats().late_chunks, 0);
    }

    #[test]
    fn a_late_chunk_drops_its_stale_actions_and_keeps_their_times() {
        let mut c = controller();
        feed(&mut c, 0.0);
        let r = c.plan(Seconds(0.0)).unwrap();
        assert!(c.plan(Seconds(0.15)).is_none(), "one inference at a time");
        for ms in 1..=350 {
            feed(&mut c, f64::from(ms) * 1e-3);
        }
        let o = c.deliver(Seconds(0.35), r.id, Ok(&chunk(0.55)));
        assert!(o.late);
        let report = o.result.unwrap();
        // Actions at 0.0, 0.1, 0.2, 0.3 s have passed at 0.35 s.
        assert_eq!(report.dropped_stale, 4);
        assert!(
            (o.actions.actions[4].t.0 - 0.4).abs() < 1e-12,
            "not re-timed"
        );
        assert_eq!(c.stats().late_chunks, 1);
        // Ticks at 0.1 … 0.3 s passed while it was in flight.
        assert!(c.plan(Seconds(0.35)).is_some());
        assert_eq!(c.stats().skipped_ticks, 2);
    }

    #[test]
    fn garbage_and_failures_are_refused_and_the_watchdog_holds() {
        let mut c = controller();
        feed(&mut c, 0.0);
        let r = c.plan(Seconds(0.0)).unwrap();
        let mut bad = chunk(0.5);
        bad.actions[15] = f32::NAN;
        let o = c.deliver(Seconds(0.01), r.id, Ok(&bad));
        assert!(matches!(
            o.result,
            Err(Rejection::Safety(ChunkError::InvalidAction { .. }))
        ));
        feed(&mut c, 0.1);
        let r = c.plan(Seconds(0.1)).unwrap();
        let o = c.deliver(Seconds(0.11), r.id, Err("boom".into()));
        assert_eq!(o.result, Err(Rejection::Policy("boom".into())));
        assert_eq!(c.stats().chunks_rejected, 2);
        // Robot state stops: hold within its 50 ms watchdog.
        c.observe(Sample::Cloud(TimedCloud {
            t: Seconds(0.2),
            points: vec![[0.5, 0.0, 0.1]; 4],
        }));
        c.step(Seconds(0.149));
        assert!(c.hold_reason().is_none());
        c.step(Seconds(0.151));
        assert!(matches!(
            c.hold_reason(),
            Some(HoldReason::Stale {
                sensor: Sensor::RobotState,
                ..
            })
        ));
        assert!(c.plan(Seconds(0.2)).is_none(), "no inference while holding");
        let events = c.drain_events();
        assert!(events.iter().any(|e| matches!(e, Event::Hold { .. })));
    }

    #[test]
    fn a_hold_forgets_what_was_commanded() {
        let mut c = controller();
        feed(&mut c, 0.0);
        let r = c.plan(Seconds(0.0)).unwrap();
        assert!(c
            .deliver(Seconds(0.01), r.id, Ok(&chunk(0.6)))
            .result
            .is_ok());
        let told = |c: &Controller| c.history().commanded_before(Seconds(0.3)).map(|a| a[0]);
        assert_eq!(told(&c), Some(0.6));
        // Robot state stops: the watchdog holds the arm where it is.
        c.step(Seconds(0.06));
        assert!(c.hold_reason().is_some());
        assert_eq!(told(&c), None, "a held arm was not told to go to 0.6");
    }
}
