//! The real-time runner of `avp run`: the [`Controller`] on the host clock, with the sensors
//! and the inference on their own threads and setpoints streamed to the NUC at the streaming
//! rate.
//!
//! One loop thread, each cycle (1 ms by default): take in the samples the sensor threads and
//! the robot link delivered, start an inference when the controller asks, hand over an answer
//! when the inference thread has one, step, send the setpoint, log. A requested stop (Ctrl-C,
//! `q`, the configured duration, a sensor that failed for good) brakes the robot to rest
//! within its limits, then the NUC is told to hold and the loop ends.

use std::sync::mpsc::{self, Receiver, TryRecvError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use avp_models::policy::Policy;

use super::config::{ConfigError, RunConfig};
use super::controller::{Controller, ControllerConfig, ControllerError, ControllerStats, Event};
use super::inference::{ActionSource, InferenceWorker, WorkerError};
use super::log::{Record, RunLog};
use super::observation::{ObservationLayout, Sample};
use super::record::{open_writer, Boundary, Recorder};
use super::sources::{robot_sample, SourceError, SourceEvent, Sources};
use crate::motion::{MotionMode, Seconds, Setpoint, SmootherConfig, SmootherStats};
use crate::robot_link::{self, RobotLink};
use crate::safety::{ActionBounds, HoldReason, SafetyConfig, StopCause, StopHandle};

/// Why a run could not start or ended in failure.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The configuration (exit code 2).
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The policy did not load.
    #[error("policy: {0}")]
    Policy(WorkerError),
    /// A sensor could not start.
    #[error(transparent)]
    Source(#[from] SourceError),
    /// The NUC bridge.
    #[error(transparent)]
    Robot(#[from] robot_link::LinkError),
    /// The NUC answered but sent no usable state.
    #[error("the NUC bridge at {0} sends no robot state")]
    NoRobotState(String),
    /// The controller refused the starting state (e.g. the arm is outside the workspace).
    #[error("cannot start: {0}")]
    Start(#[from] ControllerError),
    /// A sensor failed during the run.
    #[error("{sensor} failed: {message}")]
    Sensor {
        /// Which.
        sensor: &'static str,
        /// Why.
        message: String,
    },
    /// The inference thread died.
    #[error("inference: {0}")]
    Inference(WorkerError),
    /// The run store could not be written.
    #[error("log.store: {0}")]
    Store(#[from] avp_dataset::DatasetError),
    /// The loop thread panicked.
    #[error("the control loop panicked")]
    Panicked,
}

impl RunError {
    /// Whether this is the user's to fix in the configuration (exit code 2).
    pub fn is_bad_input(&self) -> bool {
        match self {
            RunError::Config(_) => true,
            RunError::Source(e) => e.is_bad_input(),
            RunError::Robot(robot_link::LinkError::Resolve(_)) => true,
            _ => false,
        }
    }
}

/// The live state of a run (what the status line shows), shared with the caller.
#[derive(Debug, Clone, Default)]
pub struct RunStatus {
    /// Host time of the last cycle.
    pub t: Seconds,
    /// Why the robot is held now.
    pub hold: Option<HoldReason>,
    /// Every hold so far: when it started and why.
    pub holds: Vec<(Seconds, HoldReason)>,
    /// What the smoother is doing.
    pub mode: Option<MotionMode>,
    /// The controller's counters.
    pub stats: ControllerStats,
    /// The last setpoint sent.
    pub setpoint: Option<Setpoint>,
    /// Setpoints sent.
    pub setpoints_sent: u64,
    /// Age of each sensor's newest sample (audio, point cloud, robot state).
    pub sensor_ages: [Option<Seconds>; 3],
    /// Control cycles per second over the last second.
    pub cycle_rate_hz: f64,
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct RunReport {
    /// Host time of the start.
    pub started: Seconds,
    /// How long it ran.
    pub duration: Seconds,
    /// The controller's counters.
    pub stats: ControllerStats,
    /// The smoother's counters.
    pub smoother: SmootherStats,
    /// Every hold: when and why.
    pub holds: Vec<(Seconds, HoldReason)>,
    /// Who stopped it.
    pub stopped_by: Option<StopCause>,
}

/// What the caller can set beyond the configuration.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Stop after this long (overrides `control.duration_s`).
    pub duration: Option<Duration>,
    /// Print the one-line status on stderr (overrides `log.status` when false).
    pub quiet: bool,
}

/// A running `avp run`.
pub struct RunHandle {
    stop: StopHandle,
    status: Arc<Mutex<RunStatus>>,
    thread: Option<JoinHandle<Result<RunReport, RunError>>>,
}

impl RunHandle {
    /// The stop handle (Ctrl-C, `q`, a test).
    pub fn stop_handle(&self) -> StopHandle {
        self.stop.clone()
    }

    /// A snapshot of the live state.
    pub fn status(&self) -> RunStatus {
        self.status.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Whether the loop has ended.
    pub fn is_finished(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    /// Waits for the end of the run.
    pub fn join(mut self) -> Result<RunReport, RunError> {
        match self.thread.take() {
            Some(t) => t.join().map_err(|_| RunError::Panicked)?,
            None => Err(RunError::Panicked),
        }
    }
}

impl Drop for RunHandle {
    fn drop(&mut self) {
        if let Some(t) = self.thread.take() {
            self.stop.request(StopCause::Operator);
            let _ = t.join();
        }
    }
}

/// The factory of the configured policy: loaded on the inference thread.
pub type PolicyFactory = super::inference::Factory;

/// The policy of `[policy]`, as a factory for [`start`]; a missing checkpoint is a
/// configuration error.
pub fn policy_factory(config: &RunConfig) -> Result<PolicyFactory, ConfigError> {
    let p = config.require_policy()?;
    let manifest = avp_models::checkpoint::MANIFEST_FILE;
    if !p.checkpoint.join(manifest).is_file()
        && !p.checkpoint.join("policy").join(manifest).is_file()
    {
        return Err(config.error(
            "policy.checkpoint",
            format!(
                "no checkpoint at {} (no {manifest})",
                p.checkpoint.display()
            ),
        ));
    }
    let device = avp_models::policy::parse_device(&p.device)
        .map_err(|e| config.error("policy.device", e.to_string()))?;
    let precision = p
        .precision
        .unwrap_or_else(|| avp_models::Precision::fastest_for(device));
    let (dir, threads) = (p.checkpoint.clone(), p.threads);
    Ok(Box::new(move || {
        avp_models::set_num_threads(threads);
        let policy = Policy::load_with(&dir, device, precision).map_err(|e| e.to_string())?;
        Ok(Box::new(policy) as Box<dyn ActionSource>)
    }))
}

/// The controller configuration of a run file for a policy with `shape` and N_a
/// `executed_actions` (what the bench's virtual-time evaluation builds its controller from).
pub fn controller_config(
    config: &RunConfig,
    shape: &avp_models::policy::ObservationShape,
    executed_actions: usize,
) -> ControllerConfig {
    ControllerConfig {
        safety: SafetyConfig {
            motion: SmootherConfig {
                limits: config.robot.limits,
                workspace: config.robot.workspace,
                action_bounds: ActionBounds::default(),
                rate_hz: config.control.stream_rate_hz,
                executed_actions,
                ..SmootherConfig::default()
            },
            watchdog: config.watchdog(),
        },
        layout: ObservationLayout::of(shape),
        inference_budget: config.control.inference_budget,
        seed: config.policy.as_ref().map_or(0, |p| p.seed),
        replan_every: config
            .control
            .replan_every
            .clamp(1, executed_actions.max(1)),
    }
}

/// How long the policy may take to load.
const LOAD_TIMEOUT: Duration = Duration::from_secs(120);
/// How long a stop may take to bring the robot to rest before the loop ends anyway.
const STOP_TIMEOUT: Duration = Duration::from_secs(5);
/// Without robot states this long, hello again (the bridge may have restarted).
const REHELLO_AFTER: Duration = Duration::from_secs(1);

/// Everything the loop owns.
struct Loop {
    config: RunConfig,
    controller: Controller,
    worker: InferenceWorker,
    robot: RobotLink,
    sources: Option<Sources>,
    samples: Receiver<SourceEvent>,
    log: Option<RunLog>,
    recorder: Option<Recorder>,
    status: Arc<Mutex<RunStatus>>,
    period: Duration,
    deadline: Option<Instant>,
    quiet: bool,
}

/// Starts `avp run`: loads the policy (from `policy`), connects the NUC and the sensors,
/// and runs the loop on its own thread. Startup failures are returned here.
pub fn start(
    config: RunConfig,
    policy: PolicyFactory,
    options: RunOptions,
) -> Result<RunHandle, RunError> {
    let worker = InferenceWorker::spawn(policy, LOAD_TIMEOUT).map_err(|e| match e {
        WorkerError::Load(m) => RunError::Config(config.error("policy.checkpoint", m)),
        other => RunError::Policy(other),
    })?;
    let shape = worker.shape();
    if !shape.uses_audio && config.audio.source != super::config::AudioSource::None {
        tracing::info!("the policy does not use audio; the audio source still feeds its watchdog");
    }
    if shape.uses_audio && config.audio.source == super::config::AudioSource::None {
        return Err(config
            .error("audio.source", "is \"none\" but the policy uses audio")
            .into());
    }
    let key = config.robot_key()?;
    let robot = RobotLink::connect(config.robot.nuc.as_str(), &key)?;
    let start_state = robot
        .wait_for_state(None, Duration::from_secs(2))
        .and_then(|s| robot_sample(&s))
        .ok_or_else(|| RunError::NoRobotState(config.robot.nuc.clone()))?;
    let (tx, samples) = mpsc::channel();
    let sources = Sources::start(&config, shape.n_points, tx)?;
    let t0 = Seconds::now();
    let controller_config = controller_config(&config, &shape, worker.executed_actions());
    let mut controller = Controller::new(controller_config, t0, &start_state)?;
    controller.observe(Sample::Robot(start_state));
    let log = match &config.log.file {
        Some(path) => Some(RunLog::create(path).map_err(|e| {
            config.error("log.file", format!("cannot create {}: {e}", path.display()))
        })?),
        None => None,
    };
    let recorder = match &config.log.store {
        Some(path) => {
            let writer = open_writer(path, shape.n_points, false)
                .map_err(|e| config.error("log.store", e.to_string()))?;
            let meta = avp_dataset::EpisodeMeta {
                task: "run".into(),
                container: String::new(),
                seed: controller_config.seed,
                outcome: f64::NAN,
            };
            Some(Recorder::new(
                writer,
                shape.n_points,
                config.audio.source != super::config::AudioSource::None,
                config.watchdog(),
                meta,
                t0,
                false,
            ))
        }
        None => None,
    };
    let stop = controller.stop_handle();
    let status = Arc::new(Mutex::new(RunStatus::default()));
    let duration = options.duration.or(config
        .control
        .duration
        .map(|d| Duration::from_secs_f64(d.0)));
    let mut lp = Loop {
        period: Duration::from_secs_f64(1.0 / config.control.stream_rate_hz),
        deadline: duration.map(|d| Instant::now() + d),
        quiet: options.quiet || !config.log.status,
        controller,
        worker,
        robot,
        sources: Some(sources),
        samples,
        log,
        recorder,
        status: status.clone(),
        config,
    };
    lp.log_start();
    let thread = std::thread::Builder::new()
        .name("control".into())
        .spawn(move || lp.run())
        .map_err(|e| RunError::Sensor {
            sensor: "control loop",
            message: e.to_string(),
        })?;
    Ok(RunHandle {
        stop,
        status,
        thread: Some(thread),
    })
}

impl Loop {
    fn log_start(&mut self) {
        let (audio, cloud) = self
            .sources
            .as_ref()
            .map(|s| (s.audio_name.clone(), s.cloud_name.clone()))
            .unwrap_or_default();
        let policy = self
            .config
            .policy
            .as_ref()
            .map(|p| p.checkpoint.display().to_string());
        let start = Record::Start {
            t: Seconds::now().0,
            config: self.config.file.clone(),
            audio,
            point_cloud: cloud,
            nuc: self.config.robot.nuc.clone(),
            policy,
            stream_rate_hz: self.config.control.stream_rate_hz,
        };
        if let Some(log) = self.log.as_mut() {
            log.record(start);
        }
    }

    fn run(mut self) -> Result<RunReport, RunError> {
        let started = Seconds::now();
        let mut failure: Option<RunError> = None;
        let mut stop_at: Option<Instant> = None;
        let mut next = Instant::now();
        let mut last_seq: Option<u32> = None;
        let mut last_state_at = Instant::now();
        let mut last_hello = Instant::now();
        let mut status_at = Instant::now();
        let mut cycles = 0u64;
        let mut sent = 0u64;
        let stop = self.controller.stop_handle();
        loop {
            let now = Seconds::now();
            if let Err(e) = self.take_samples() {
                failure.get_or_insert(e);
                stop.request(StopCause::Operator);
            }
            if let Some(received) = self.robot.latest() {
                if last_seq != Some(received.state.seq) {
                    last_seq = Some(received.state.seq);
                    last_state_at = Instant::now();
                    if let Some(s) = robot_sample(&received) {
                        self.observe(Sample::Robot(s));
                    }
                }
            }
            self.rehello_if_silent(last_state_at, &mut last_hello);
            if let Err(e) = self.infer(now) {
                failure.get_or_insert(e);
                stop.request(StopCause::Operator);
            }
            let setpoint = self.controller.step(now);
            if self.robot.send_setpoint(&setpoint).is_ok() {
                sent += 1;
            }
            self.log_cycle(&setpoint, sent);
            cycles += 1;
            if status_at.elapsed() >= Duration::from_secs(1) {
                let rate = cycles as f64 / status_at.elapsed().as_secs_f64();
                self.publish_status(now, &setpoint, sent, rate, true);
                (status_at, cycles) = (Instant::now(), 0);
            } else if cycles.is_multiple_of(20) {
                self.publish_status(now, &setpoint, sent, f64::NAN, false);
            }
            if self.deadline.is_some_and(|d| Instant::now() >= d) {
                stop.request(StopCause::Operator);
            }
            if stop.requested().is_some() {
                let at = *stop_at.get_or_insert_with(Instant::now);
                if self.controller.stopped() || at.elapsed() > STOP_TIMEOUT {
                    break;
                }
            }
            next += self.period;
            let now_i = Instant::now();
            if next > now_i {
                std::thread::sleep(next - now_i);
            } else if now_i - next > self.period * 20 {
                // Descheduled for a while: resume the cadence rather than burst to catch up.
                next = now_i;
            }
        }
        let setpoint = *self.controller.last_setpoint();
        self.publish_status(Seconds::now(), &setpoint, sent, f64::NAN, false);
        self.finish(started, failure)
    }

    fn observe(&mut self, sample: Sample) {
        if let (Sample::Audio(f), Some(log)) = (&sample, self.log.as_mut()) {
            let arrived = Seconds::now();
            if self.config.log.frames {
                log.frame(arrived, f);
            }
            if f.frame.onset_us.is_some() {
                log.onset(arrived, f);
            }
        }
        if let Some(r) = self.recorder.as_mut() {
            r.observe(sample.clone());
        }
        self.controller.observe(sample);
    }

    fn take_samples(&mut self) -> Result<(), RunError> {
        loop {
            match self.samples.try_recv() {
                Ok(SourceEvent::Sample(s)) => self.observe(s),
                Ok(SourceEvent::Failed { source, message }) => {
                    tracing::error!("{source} failed: {message}");
                    return Err(RunError::Sensor {
                        sensor: source,
                        message,
                    });
                }
                // A source that ended (a replay without loop) is the watchdog's business.
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => return Ok(()),
            }
        }
    }

    fn rehello_if_silent(&mut self, last_state_at: Instant, last_hello: &mut Instant) {
        if last_state_at.elapsed() < REHELLO_AFTER || last_hello.elapsed() < REHELLO_AFTER {
            return;
        }
        *last_hello = Instant::now();
        // A new session offer: the bridge may have restarted and lost ours.
        let _ = self.robot.rehello();
    }

    fn infer(&mut self, now: Seconds) -> Result<(), RunError> {
        if let Some(request) = self.controller.plan(now) {
            self.worker.submit(request).map_err(RunError::Inference)?;
        }
        while let Some(result) = self.worker.poll().map_err(RunError::Inference)? {
            let arrived = Seconds::now();
            let chunk = result.chunk.as_ref().map_err(|e| e.clone());
            self.controller.deliver(arrived, result.id, chunk);
        }
        Ok(())
    }

    fn log_cycle(&mut self, setpoint: &Setpoint, sent: u64) {
        let events = self.controller.drain_events();
        let every = u64::from(self.config.log.setpoint_every);
        let hold = self.controller.hold_reason().map(|h| h.to_string());
        if let Some(log) = self.log.as_mut() {
            for e in &events {
                log.event(e);
            }
            if sent.is_multiple_of(every) {
                let measured = self
                    .controller
                    .history()
                    .newest_state()
                    .map(|s| s.pose.position.into());
                log.setpoint(setpoint, measured, hold);
            }
        }
        {
            let mut status = self.status.lock().unwrap_or_else(|e| e.into_inner());
            for e in &events {
                if let Event::Hold { t, reason } = e {
                    status.holds.push((*t, *reason));
                }
            }
        }
        if let Some(r) = self.recorder.as_mut() {
            if let Err(e) = r.advance(setpoint.t) {
                tracing::warn!("log.store: {e}");
            }
        }
    }

    fn publish_status(
        &mut self,
        now: Seconds,
        setpoint: &Setpoint,
        sent: u64,
        rate: f64,
        line: bool,
    ) {
        let ages = self.controller.sensor_ages(now);
        let hold = self.controller.hold_reason();
        let stats = *self.controller.stats();
        {
            let mut s = self.status.lock().unwrap_or_else(|e| e.into_inner());
            s.t = now;
            s.hold = hold;
            s.mode = Some(self.controller.mode());
            s.stats = stats;
            s.setpoint = Some(*setpoint);
            s.setpoints_sent = sent;
            s.sensor_ages = ages;
            if rate.is_finite() {
                s.cycle_rate_hz = rate;
            }
        }
        if !line {
            return;
        }
        let text = status_line(rate, &stats, &ages, hold.as_ref(), self.controller.mode());
        if !self.quiet {
            eprint!("\r{text}\x1b[K");
        }
        if let Some(log) = self.log.as_mut() {
            let ms = |a: Option<Seconds>| a.map(|a| (a.0 * 1e3).round());
            log.record(Record::Status {
                t: now.0,
                rate_hz: rate.is_finite().then(|| (rate * 10.0).round() / 10.0),
                latency_ms: (stats.last_latency.0 * 1e3).round(),
                ages_ms: ages.map(ms),
                hold: hold.map(|h| h.to_string()),
                line: text,
            });
            log.flush();
        }
    }

    fn finish(
        mut self,
        started: Seconds,
        failure: Option<RunError>,
    ) -> Result<RunReport, RunError> {
        let _ = self.robot.send_hold();
        if let Some(s) = self.sources.take() {
            s.stop();
        }
        let end = Seconds::now();
        let stats = *self.controller.stats();
        let smoother = *self.controller.smoother_stats();
        if let Some(log) = self.log.as_mut() {
            log.record(Record::End {
                t: end.0,
                stats: format!("{stats:?}"),
                smoother: format!("{smoother:?}"),
                error: failure.as_ref().map(|e| e.to_string()),
            });
            log.flush();
        }
        if !self.quiet {
            eprintln!();
        }
        let mut store_error = None;
        if let Some(mut r) = self.recorder.take() {
            r.mark(end, Boundary::Finish);
            match r.finish() {
                Ok((path, s)) => tracing::info!(steps = s.steps, "run store {}", path.display()),
                Err(e) => store_error = Some(RunError::Store(e)),
            }
        }
        if let Some(e) = failure.or(store_error) {
            return Err(e);
        }
        let holds = self
            .status
            .lock()
            .map(|s| s.holds.clone())
            .unwrap_or_default();
        Ok(RunReport {
            started,
            duration: end - started,
            stats,
            smoother,
            holds,
            stopped_by: self.controller.stop_handle().requested(),
        })
    }
}

/// The live one-line status: control rate, inference latency, chunks, watchdog ages, hold.
pub fn status_line(
    rate: f64,
    stats: &ControllerStats,
    ages: &[Option<Seconds>; 3],
    hold: Option<&HoldReason>,
    mode: MotionMode,
) -> String {
    let age = |a: Option<Seconds>| a.map_or("—".to_string(), |a| format!("{:.0}", a.0 * 1e3));
    let state = match hold {
        Some(h) => format!("HOLD: {h}"),
        None => format!("{mode:?}"),
    };
    format!(
        "{rate:5.0} Hz | infer {:.0} ms (mean {:.0}, max {:.0}) | chunks {} ok {} refused {} late | stale actions {} | ages ms: audio {} cloud {} robot {} | {state}",
        stats.last_latency.0 * 1e3,
        stats.mean_latency().0 * 1e3,
        stats.max_latency.0 * 1e3,
        stats.chunks_accepted,
        stats.chunks_rejected,
        stats.late_chunks,
        stats.stale_actions,
        age(ages[0]),
        age(ages[1]),
        age(ages[2]),
    )
}
