//! `avp-hil eval --realtime`: one simulated episode with the policy in the loop through the
//! deployment path, every part on its own as at the robot: the emulated MCU behind a pty
//! hearing the simulated world's audio live ([`avp_emulators::mcu::Harness::start_live`]), the emulated
//! NUC over UDP moving the simulated arm ([`avp_emulators::nuc::EmulatedNuc`] around [`WorldArm`]), the
//! point-cloud TCP stream ([`avp_host::run::cloud_stream`]), and `avp run --config …` as a
//! child process, stopped with SIGINT as a user's Ctrl-C would.
//!
//! One place advances simulated time: the loop of [`run_episode`] steps the [`World`] in 1 ms
//! ticks paced by the wall clock, forwards the new audio samples to the MCU, renders a cloud
//! every [`CLOUD_PERIOD_S`] and watches the commanded pose (the setpoint the NUC applied last)
//! at 10 Hz for the task's [`crate::loops::episode_end::DoneRule`]. The NUC thread only sets the arm's
//! target and reads its measured state; it never steps the world. This loop is its own — the
//! wall clock paces it and `avp run` is another process — but an episode ends, settles and is
//! scored as in the virtual-time loops ([`crate::loops::episode::Episode`]).
//!
//! The episode clock starts when the NUC applies its first setpoint (`avp run` is up and has
//! every sensor); until then the world runs with the arm at rest so the sensors stream. Every
//! setpoint the NUC applies is kept with its arrival time, to check it against the limits of
//! the generated configuration and to map `avp run`'s host time (its run log) onto ours.
//! Asked for a trace, the loop also samples the world at 10 Hz for the episode's picture, and
//! `avp run` logs every frame it receives ([`crate::loops::realtime_trace`]).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc::{self, Sender};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use avp_emulators::faults::FaultSpec;
use avp_emulators::mcu::{Harness, HarnessOptions, LivePcm, Pace};
use avp_emulators::nuc::{CommandedPose, EmulatedNuc, ModelState, NucConfig, RobotModel, READY_Q};
use avp_host::motion::{AxisLimits, Limits};
use avp_host::point_cloud::WorkspaceBox;
use avp_host::run::cloud_stream::{spawn_server, StreamCloud};
use avp_host::run::log::{self as run_log, Record};
use avp_host::safety::Workspace;
use avp_models::checkpoint::{self, Manifest};
use avp_protocol::host_time;
use avp_protocol::nuc_link::{ErrorFlags, Setpoint};
use nalgebra::Vector3;

use crate::error::HilError;
use crate::eval::episode_trace::EpisodeTrace;
use crate::eval::score::Verdict;
use crate::loops::episode::{noise_seed, Ending, Episode};
use crate::loops::host_loop::robot_workspace;
use crate::loops::realtime_trace::TraceRecorder;
use crate::sim::pose::Pose;
use crate::sim::task::TaskKind;
use crate::sim::world::{EpisodeSpec, World, PHYSICS_HZ, TICKS_PER_STEP};

/// Time between rendered clouds (s): 30 Hz, the D455's rate.
pub const CLOUD_PERIOD_S: f64 = 1.0 / 30.0;
/// How long `avp run` may take to send its first setpoint (loading libtorch and the policy on
/// a loaded machine, connecting to every sensor).
pub const STARTUP_TIMEOUT_S: f64 = 60.0;
/// How long `avp run` may take to stop after SIGINT (it brakes to rest first).
pub const STOP_TIMEOUT_S: f64 = 10.0;
/// Ticks the world may fall behind the wall clock before the lag is dropped rather than
/// caught up in a burst (a descheduled process).
const MAX_CATCH_UP_TICKS: u64 = 50;
/// Relative slack on the limit checks (µs time stamps and f32 setpoints).
const LIMIT_SLACK: f64 = 0.02;
/// Absolute slack on the workspace check (m; f32 positions).
const WORKSPACE_SLACK_M: f64 = 1e-4;

/// How to run a realtime episode.
#[derive(Debug, Clone, PartialEq)]
pub struct RealtimeOptions {
    /// The `avp` binary (None: next to the current executable, see [`find_avp`]).
    pub avp_bin: Option<PathBuf>,
    /// The real firmware under QEMU instead of the firmware core in process.
    pub qemu: bool,
    /// Kill one part mid-episode (the watchdog check).
    pub watchdog_kill: Option<Kill>,
    /// Where the configuration, run log and `avp run`'s output go.
    pub work_dir: PathBuf,
    /// Cut the episode off after this long (s; None: the task's time limit).
    pub max_s: Option<f64>,
    /// Add a click to the microphone's sound at this episode time (s), to measure the
    /// latency from an audio onset to the first setpoint that reflects it.
    pub click_at_s: Option<f64>,
    /// Keep the episode's [`EpisodeTrace`] (for its picture): `avp run` then logs every wire
    /// frame it receives.
    pub trace: bool,
}

impl RealtimeOptions {
    /// In-process MCU, no kill, the task's time limit, files under `work_dir`.
    pub fn new(work_dir: impl Into<PathBuf>) -> Self {
        Self {
            avp_bin: None,
            qemu: false,
            watchdog_kill: None,
            work_dir: work_dir.into(),
            max_s: None,
            click_at_s: None,
            trace: false,
        }
    }
}

/// A part stopped abruptly at `at_s` seconds of episode time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kill {
    /// The emulated MCU (the serial device vanishes): audio goes stale.
    Mcu { at_s: f64 },
    /// The emulated NUC (no more robot states): robot state goes stale.
    Nuc { at_s: f64 },
}

impl Kill {
    /// When, in seconds of episode time.
    pub fn at_s(&self) -> f64 {
        match *self {
            Kill::Mcu { at_s } | Kill::Nuc { at_s } => at_s,
        }
    }

    /// The sensor `avp run` should name when it holds ("audio stale for …").
    pub fn sensor(&self) -> &'static str {
        match self {
            Kill::Mcu { .. } => "audio",
            Kill::Nuc { .. } => "robot state",
        }
    }
}

/// What a realtime episode did.
#[derive(Debug, Clone, PartialEq)]
pub struct RealtimeEpisode {
    /// The task's outcome (after [`crate::loops::episode::SETTLE_S`] of settling), and whether the time limit ended
    /// the episode before its done rule did.
    pub verdict: Verdict,
    /// Episode time from the first setpoint to the stop (s).
    pub duration_s: f64,
    /// Setpoints the NUC applied.
    pub setpoints: usize,
    /// Applied setpoints that broke a velocity, acceleration or gripper-rate limit of the
    /// configuration, or left its workspace box.
    pub limit_violations: usize,
    /// After a kill: seconds from the kill to `avp run`'s first hold, and its reason as the
    /// run log gives it (None: no kill, or no hold reported).
    pub hold: Option<(f64, String)>,
    /// After a kill: seconds from the kill until the setpoints the NUC applies are at rest
    /// (zero velocity) for good (None: no kill, or no setpoint reached the NUC after it).
    pub still_s: Option<f64>,
    /// The run log (JSON lines).
    pub run_log: PathBuf,
    /// Inference latency of each chunk in the run log (ms).
    pub latency_ms: Vec<f64>,
    /// `avp run`'s exit code (-1: killed by a signal).
    pub exit_code: i32,
    /// `avp run`'s closing line ("ran 6.1 s: … stopped by Ctrl-C"), empty if it gave none.
    pub summary: String,
    /// Clouds streamed per second of episode.
    pub cloud_rate_hz: f64,
    /// Setpoints applied per second of episode.
    pub setpoint_rate_hz: f64,
    /// Streaming jitter: |interval − nominal period| between setpoints arriving at the NUC,
    /// median and 99th percentile (ms).
    pub jitter_ms: (f64, f64),
    /// After a click: its latency to the host (the onset frame's arrival) and to the first
    /// setpoint that reflects it (the next 1 ms cycle after the first chunk whose
    /// observation was taken once the onset frame had arrived), ms.
    pub click_latency_ms: Option<ClickLatency>,
    /// The trace, when asked for ([`RealtimeOptions::trace`]).
    pub trace: Option<EpisodeTrace>,
    /// Wall time the world gave up after stalls (s): a bench too busy to keep real time. The
    /// microphone's sample clock follows the world, so `avp run` reads the audio as this much
    /// older, and its watchdog holds once that passes its limit.
    pub world_lag_s: f64,
}

/// The latency of an audio onset through the whole loop (ms from the click at the microphone).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClickLatency {
    /// To the host: the frame carrying the onset has arrived.
    pub to_host_ms: f64,
    /// To the first setpoint computed from a chunk that saw it.
    pub to_setpoint_ms: f64,
}

/// Runs one episode of `spec` with the policy in `policy_dir` through `avp run` in real time
/// (see the module documentation).
pub fn run_episode(
    spec: EpisodeSpec,
    policy_dir: &Path,
    opts: &RealtimeOptions,
) -> Result<RealtimeEpisode, HilError> {
    let limit_s = episode_limit(spec.task, opts)?;
    let episode = Episode::new(
        spec.task,
        Ending {
            max_s: Some(limit_s),
            ..Ending::for_task(spec.task)
        },
    );
    let avp = match &opts.avp_bin {
        Some(p) if p.is_file() => p.clone(),
        Some(p) => {
            return Err(HilError::BadInput(format!(
                "avp binary {} not found: build it with cargo build -p avp-host",
                p.display()
            )))
        }
        None => find_avp()?,
    };
    // The generated configuration resolves paths against its own folder: make ours absolute.
    let absolute = |p: &Path| std::path::absolute(p).map_err(|e| HilError::io(p, e));
    let policy_dir = &absolute(policy_dir)?;
    let manifest = policy_manifest(policy_dir)?;
    let work_dir = absolute(&opts.work_dir)?;
    std::fs::create_dir_all(&work_dir).map_err(|e| HilError::io(&work_dir, e))?;
    let mut session = Session::start(spec, manifest.config.n_points, opts.qemu)?;
    session.trace = opts.trace.then(|| TraceRecorder::new(&spec));
    let files = RunFiles::new(&work_dir);
    let config = session.config_text(spec, policy_dir, limit_s, &files);
    std::fs::write(&files.config, config).map_err(|e| HilError::io(&files.config, e))?;
    let mut child = spawn_avp(&avp, &files)?;
    let outcome = session.drive(&mut child, episode, opts, &files);
    let status = stop_avp(&mut child, &mut session);
    let run = outcome?;
    let status = status?;
    session.finish(run, status, &files, opts.watchdog_kill)
}

/// The `avp` binary next to the current executable (`target/<profile>/avp`, also from a test
/// binary in `target/<profile>/deps`).
pub fn find_avp() -> Result<PathBuf, HilError> {
    let exe = std::env::current_exe().map_err(|e| HilError::Runtime(e.to_string()))?;
    let dir = exe.parent().unwrap_or(Path::new("."));
    let candidates = [dir.join("avp"), dir.join("..").join("avp")];
    candidates.into_iter().find(|p| p.is_file()).ok_or_else(|| {
        HilError::BadInput(format!(
            "the avp binary is not in {}: build it with cargo build -p avp-host",
            dir.display()
        ))
    })
}

/// A tiny hierarchical policy with random weights (`PolicyConfig::tiny`) whose normalisers keep
/// every action within 5 cm of `around`, at its orientation (±1e-3 on the rotation columns),
/// closure 0 … 1: a stand-in for a trained checkpoint in bench tests. Saved as `dir/policy`.
pub fn random_policy(dir: &Path, around: &Pose, seed: i64) -> Result<PathBuf, HilError> {
    let out = dir.join("policy");
    avp_models::fixtures::random_tiny_near(&out, &around.to_vec10(), seed)
        .map_err(|e| HilError::Runtime(e.to_string()))?;
    Ok(out)
}

/// The episode's time limit: `max_s` if given (positive, finite) and sooner, else the task's.
fn episode_limit(task: TaskKind, opts: &RealtimeOptions) -> Result<f64, HilError> {
    if let Some(s) = opts.max_s.filter(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(HilError::BadInput(format!(
            "the episode time limit must be a positive number of seconds, got {s}"
        )));
    }
    let ending = Ending {
        max_s: opts.max_s,
        ..Ending::for_task(task)
    };
    let limit = Episode::new(task, ending).limit_s();
    if let Some(kill) = opts.watchdog_kill {
        let at = kill.at_s();
        if !(at.is_finite() && at > 0.0 && at < limit) {
            return Err(HilError::BadInput(format!(
                "the kill time must lie within the episode (0 … {limit} s), got {at}"
            )));
        }
    }
    Ok(limit)
}

/// The checkpoint's manifest (a checkpoint folder, or a training output with `policy/`).
fn policy_manifest(dir: &Path) -> Result<Manifest, HilError> {
    let nested = dir.join("policy");
    let dir = if !dir.join(checkpoint::MANIFEST_FILE).is_file() && nested.is_dir() {
        nested
    } else {
        dir.to_path_buf()
    };
    checkpoint::read_manifest(&dir).map_err(|e| HilError::BadInput(e.to_string()))
}

/// The files of one run inside the work folder.
struct RunFiles {
    config: PathBuf,
    log: PathBuf,
    stdout: PathBuf,
    stderr: PathBuf,
}

impl RunFiles {
    fn new(dir: &Path) -> Self {
        Self {
            config: dir.join("robot.toml"),
            log: dir.join("run.jsonl"),
            stdout: dir.join("avp-run.stdout"),
            stderr: dir.join("avp-run.stderr"),
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// A setpoint as the NUC applied it, with its arrival in our host time (µs).
#[derive(Debug, Clone)]
struct Received {
    at_us: u64,
    setpoint: Setpoint,
}

/// The simulated world's arm as the emulated NUC drives it: setpoints become the world's
/// end-effector target, the state is the world's measured pose. It never steps the world: the
/// episode loop owns simulated time.
pub struct WorldArm {
    world: Arc<Mutex<World>>,
    received: Arc<Mutex<Vec<Received>>>,
}

impl RobotModel for WorldArm {
    fn command(&mut self, target: &CommandedPose) {
        let pose = Pose::new(target.position, target.orientation, target.gripper);
        lock(&self.world).set_target(pose);
    }

    fn step(&mut self, _dt: f64) {}

    fn state(&self) -> ModelState {
        let p = lock(&self.world).measured_state();
        ModelState {
            position: p.position,
            orientation: p.orientation,
            joint_positions: READY_Q,
            gripper: p.closure,
            errors: ErrorFlags::NONE,
        }
    }

    fn observe_setpoint(&mut self, setpoint: &Setpoint) {
        lock(&self.received).push(Received {
            at_us: host_time::now_us(),
            setpoint: setpoint.clone(),
        });
    }
}

/// What the loop hands to [`Session::finish`].
struct Ran {
    /// Host time (ours, µs) of the first setpoint and of the end of the episode.
    started_us: u64,
    ended_us: u64,
    /// Our host time of the kill (µs).
    killed_us: Option<u64>,
    /// Our host time of the click's first sample (µs).
    click_us: Option<u64>,
    clouds: usize,
    /// The episode as it ended (by its done rule, or not).
    episode: Episode,
}

/// Every part of the bench, and the world they share.
struct Session {
    world: Arc<Mutex<World>>,
    received: Arc<Mutex<Vec<Received>>>,
    mic: LivePcm,
    bench: Option<Harness>,
    nuc: Option<EmulatedNuc<WorldArm>>,
    /// The NUC link's key file for `avp run` (mode 0600, in a temporary folder of its own).
    key_file: PathBuf,
    _key_dir: tempfile::TempDir,
    clouds: Option<Sender<StreamCloud>>,
    cloud_addr: SocketAddr,
    crop: WorkspaceBox,
    workspace: Workspace,
    limits: Limits,
    clock: Clock,
    audio_sent: usize,
    /// World tick at which to click, until it has been played.
    click_tick: Option<u64>,
    /// Our host time of the click's first sample once played.
    click_us: Option<u64>,
    /// The episode's trace being recorded, if asked for.
    trace: Option<TraceRecorder>,
}

impl Session {
    /// Builds the world and starts the MCU, the NUC and the cloud server around it.
    fn start(spec: EpisodeSpec, n_points: usize, qemu: bool) -> Result<Self, HilError> {
        let mut world = World::new(spec, n_points);
        world.record_audio();
        let crop = world.workspace();
        // The box the virtual-time host loop keeps the arm in, so both loops hold it alike.
        let workspace = robot_workspace(&world)?;
        let world = Arc::new(Mutex::new(world));
        let received = Arc::new(Mutex::new(Vec::new()));
        let mic = LivePcm::new();
        let bench = Harness::start_live(bench_options(qemu), mic.clone())
            .map_err(|e| HilError::Runtime(format!("emulated MCU: {e}")))?;
        let arm = WorldArm {
            world: world.clone(),
            received: received.clone(),
        };
        let key_dir = tempfile::Builder::new()
            .prefix("avp-nuc-key")
            .tempdir()
            .map_err(|e| HilError::Runtime(format!("key folder: {e}")))?;
        let key_file = key_dir.path().join("nuc.key");
        let key = avp_host::robot_link::write_key_file(&key_file)
            .map_err(|e| HilError::io(&key_file, e))?;
        let nuc = EmulatedNuc::spawn(NucConfig::new(key), arm)
            .map_err(|e| HilError::Runtime(format!("emulated NUC: {e}")))?;
        let (tx, rx) = mpsc::channel();
        let (cloud_addr, _server) = spawn_server("127.0.0.1:0", rx)
            .map_err(|e| HilError::Runtime(format!("cloud server: {e}")))?;
        Ok(Self {
            world,
            received,
            mic,
            bench: Some(bench),
            nuc: Some(nuc),
            key_file,
            _key_dir: key_dir,
            clouds: Some(tx),
            cloud_addr,
            crop,
            workspace,
            limits: Limits::default(),
            clock: Clock::new(),
            audio_sent: 0,
            click_tick: None,
            click_us: None,
            trace: None,
        })
    }

    /// The `avp run` configuration for this bench.
    fn config_text(
        &self,
        spec: EpisodeSpec,
        policy: &Path,
        limit_s: f64,
        files: &RunFiles,
    ) -> String {
        let pty = self
            .bench
            .as_ref()
            .map_or(PathBuf::new(), |b| b.path().into());
        let nuc = self.nuc.as_ref().map(|n| n.local_addr());
        let triple = |v: [f32; 3]| format!("[{}, {}, {}]", v[0], v[1], v[2]);
        let vec3 = |v: Vector3<f64>| format!("[{}, {}, {}]", v.x, v.y, v.z);
        let axis = |a: AxisLimits| format!("[{}, {}, {}]", a.velocity, a.acceleration, a.jerk);
        let quoted = |p: &Path| format!("{:?}", p.display().to_string());
        format!(
            "# Written by avp-hil eval --realtime for {task} (episode seed {seed}).\n\
             [policy]\ncheckpoint = {policy}\nthreads = 1\nseed = {noise}\n\n\
             [control]\nduration_s = {duration}\n\n\
             [audio]\nsource = \"serial\"\nport = {pty}\n\n\
             [point_cloud]\nsource = \"sim\"\ncrop_min = {crop_min}\ncrop_max = {crop_max}\n\n\
             [point_cloud.sim]\naddress = \"{cloud}\"\nframe = \"base\"\n\n\
             [robot]\nnuc = \"{nuc}\"\nkey_file = {key}\nworkspace_min = {ws_min}\nworkspace_max = {ws_max}\n\n\
             [robot.limits]\ntranslation = {lt}\nrotation = {lr}\ngripper = {lg}\n\n\
             [log]\nfile = {log}\nsetpoint_every = 10\nstatus = false\nframes = {frames}\n",
            task = spec.task,
            seed = spec.seed,
            noise = noise_seed(&spec),
            policy = quoted(policy),
            // A backstop only: the bench stops the run itself at the end of the episode.
            duration = limit_s + STARTUP_TIMEOUT_S + STOP_TIMEOUT_S,
            pty = quoted(&pty),
            crop_min = triple(self.crop.min),
            crop_max = triple(self.crop.max),
            cloud = self.cloud_addr,
            nuc = nuc.map_or(String::new(), |a| a.to_string()),
            key = quoted(&self.key_file),
            ws_min = vec3(self.workspace.min()),
            ws_max = vec3(self.workspace.max()),
            lt = axis(self.limits.translation),
            lr = axis(self.limits.rotation),
            lg = axis(self.limits.gripper),
            log = quoted(&files.log),
            frames = self.trace.is_some(),
        )
    }

    /// Runs the world in real time until the episode is over: until `avp run` has started,
    /// then until `episode` is out of time or its done rule fires, killing a part on the way if
    /// asked. Errors if `avp run` never starts or exits by itself with a failure.
    fn drive(
        &mut self,
        child: &mut Child,
        mut episode: Episode,
        opts: &RealtimeOptions,
        files: &RunFiles,
    ) -> Result<Ran, HilError> {
        let kill = opts.watchdog_kill;
        let startup = Instant::now();
        while self.setpoint_count() == 0 {
            self.pace();
            if let Some(status) = child.try_wait().ok().flatten() {
                return Err(exited_early(status, files));
            }
            if startup.elapsed().as_secs_f64() > STARTUP_TIMEOUT_S {
                return Err(HilError::Runtime(format!(
                    "avp run sent no setpoint within {STARTUP_TIMEOUT_S} s (see {})",
                    files.stderr.display()
                )));
            }
        }
        let started_us = host_time::now_us();
        let t0 = self.clock.ticks;
        self.click_tick = opts
            .click_at_s
            .map(|s| t0 + (s * f64::from(PHYSICS_HZ)).round() as u64);
        let mut killed_us = None;
        let mut clouds = 0;
        let mut next_watch = t0 + u64::from(TICKS_PER_STEP);
        self.watch(0.0);
        loop {
            clouds += self.pace();
            let t = (self.clock.ticks - t0) as f64 / f64::from(PHYSICS_HZ);
            if episode.out_of_time(t) {
                break;
            }
            if self.clock.ticks >= next_watch {
                next_watch += u64::from(TICKS_PER_STEP);
                if episode.watch(&self.watch(t)) {
                    break;
                }
            }
            if let Some(k) = kill.filter(|k| killed_us.is_none() && t >= k.at_s()) {
                // Stamped before the kill: stopping a part may take a while (the bench joins
                // its threads), and the part is silent from the start of it.
                killed_us = Some(host_time::now_us());
                self.kill(k);
            }
            if let Some(status) = child.try_wait().ok().flatten() {
                if !status.success() {
                    return Err(exited_early(status, files));
                }
                break;
            }
        }
        Ok(Ran {
            started_us,
            ended_us: host_time::now_us(),
            killed_us,
            click_us: self.click_us,
            clouds,
            episode,
        })
    }

    /// One pass of the loop: steps the world up to the wall clock in 1 ms ticks, forwards the
    /// new audio, streams a cloud when one is due, then sleeps until the next tick. Returns
    /// the clouds sent (0 or 1).
    fn pace(&mut self) -> usize {
        let due = self.clock.due();
        let mut world = lock(&self.world);
        while self.clock.ticks < due {
            world.step(1.0 / f64::from(PHYSICS_HZ));
            self.clock.ticks += 1;
        }
        let new = &world.recorded_audio()[self.audio_sent..];
        self.audio_sent += new.len();
        // The 1 ms path pushes the world's samples as they are; only the click copies them.
        let audio = if self.click_tick.is_some_and(|at| self.clock.ticks >= at) {
            self.click_tick = None;
            let mut audio = new.to_vec();
            self.click_us = Some(add_click(&mut audio));
            std::borrow::Cow::Owned(audio)
        } else {
            std::borrow::Cow::Borrowed(new)
        };
        if self.bench.is_some() {
            self.mic.push(&audio);
        }
        let mut sent = 0;
        if self.clock.cloud_due() {
            let points = world.point_cloud();
            drop(world);
            let cloud = StreamCloud {
                t_host_us: host_time::now_us(),
                points,
            };
            if let Some(tx) = &self.clouds {
                sent = usize::from(tx.send(cloud).is_ok());
            }
        } else {
            drop(world);
        }
        self.clock.sleep_to_next_tick();
        sent
    }

    /// The commanded pose at episode time `t` (s), for the done rule; traced if asked.
    fn watch(&mut self, t: f64) -> Pose {
        let world = lock(&self.world);
        let commanded = world.target();
        if let Some(tr) = self.trace.as_mut() {
            let measured = world.last_measured_state();
            tr.sample(t, &commanded, &measured, &world.privileged());
        }
        commanded
    }

    fn setpoint_count(&self) -> usize {
        lock(&self.received).len()
    }

    /// Stops a part abruptly.
    fn kill(&mut self, kill: Kill) {
        match kill {
            Kill::Mcu { .. } => {
                self.mic.close();
                drop(self.bench.take());
            }
            Kill::Nuc { .. } => drop(self.nuc.take()),
        }
    }

    /// Stops every part, lets the world settle and gathers the episode's figures.
    fn finish(
        mut self,
        ran: Ran,
        status: ExitStatus,
        files: &RunFiles,
        kill: Option<Kill>,
    ) -> Result<RealtimeEpisode, HilError> {
        drop(self.nuc.take());
        drop(self.bench.take());
        drop(self.clouds.take());
        let received = std::mem::take(&mut *lock(&self.received));
        let contents =
            run_log::read(&files.log).map_err(|e| HilError::Runtime(format!("run log: {e}")))?;
        if let Some(line) = contents.cut_off {
            tracing::warn!("{}: line {line} cut off: left out", files.log.display());
        }
        let records = contents.records;
        let log = RunLogSummary::new(&records);
        let offset = clock_offset_us(&received);
        let killed = kill.and(ran.killed_us);
        let hold = killed.and_then(|k| log.first_hold_after(k, offset));
        let still_s = killed.and_then(|k| at_rest_after(&received, k));
        let duration_s = ran.ended_us.saturating_sub(ran.started_us) as f64 * 1e-6;
        // Without a setpoint there was no episode (drive fails first): any offset will do.
        let trace = self
            .trace
            .take()
            .map(|tr| tr.finish(&records, offset.unwrap_or(0)));
        let click_latency_ms = ran
            .click_us
            .zip(offset)
            .and_then(|(c, o)| log.click_latency(c, o));
        let jitter_ms = jitter_ms(&received, &ran);
        let mut world = lock(&self.world);
        Ok(RealtimeEpisode {
            verdict: ran.episode.finish(&mut world, false),
            duration_s,
            setpoints: received.len(),
            limit_violations: limit_violations(&received, &self.limits, &self.workspace),
            hold,
            still_s,
            run_log: files.log.clone(),
            latency_ms: log.latency_ms,
            exit_code: status.code().unwrap_or(-1),
            summary: last_summary(&files.stderr),
            cloud_rate_hz: ran.clouds as f64 / duration_s.max(1e-9),
            setpoint_rate_hz: received
                .iter()
                .filter(|r| r.at_us >= ran.started_us && r.at_us <= ran.ended_us)
                .count() as f64
                / duration_s.max(1e-9),
            jitter_ms,
            click_latency_ms,
            trace,
            world_lag_s: self.clock.dropped as f64 / f64::from(PHYSICS_HZ),
        })
    }
}

fn bench_options(qemu: bool) -> HarnessOptions {
    HarnessOptions {
        pcm: Vec::new(),
        qemu,
        firmware: avp_emulators::mcu::qemu::default_firmware(),
        icount: false,
        pace: Pace::Realtime,
        looping: false,
        faults: FaultSpec::default(),
        link: None,
    }
}

/// Wall-clock pacing of the world's 1 ms ticks.
struct Clock {
    start: Instant,
    /// Ticks simulated.
    ticks: u64,
    /// Ticks of wall time given up after stalls (the world then lags the wall clock).
    dropped: u64,
    next_cloud: u64,
}

impl Clock {
    fn new() -> Self {
        Self {
            start: Instant::now(),
            ticks: 0,
            dropped: 0,
            next_cloud: 0,
        }
    }

    /// The tick count the world should have reached now; a lag above
    /// [`MAX_CATCH_UP_TICKS`] is given up rather than run in a burst.
    fn due(&mut self) -> u64 {
        let wall = (self.start.elapsed().as_secs_f64() * f64::from(PHYSICS_HZ)) as u64;
        let due = wall - self.dropped;
        if due > self.ticks + MAX_CATCH_UP_TICKS {
            self.dropped += due - self.ticks - MAX_CATCH_UP_TICKS;
            return self.ticks + MAX_CATCH_UP_TICKS;
        }
        due
    }

    /// Whether a cloud is due (every [`CLOUD_PERIOD_S`] of simulated time).
    fn cloud_due(&mut self) -> bool {
        if self.ticks < self.next_cloud {
            return false;
        }
        let period = (CLOUD_PERIOD_S * f64::from(PHYSICS_HZ)).round() as u64;
        self.next_cloud = self.ticks + period;
        true
    }

    fn sleep_to_next_tick(&self) {
        let next = (self.ticks + self.dropped + 1) as f64 / f64::from(PHYSICS_HZ);
        let wait = next - self.start.elapsed().as_secs_f64();
        if wait > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(wait));
        }
    }
}

/// Starts `avp run --config FILE --quiet` with its output in files; it gets SIGINT (a smooth
/// stop) if this thread dies first.
fn spawn_avp(avp: &Path, files: &RunFiles) -> Result<Child, HilError> {
    let out = std::fs::File::create(&files.stdout).map_err(|e| HilError::io(&files.stdout, e))?;
    let err = std::fs::File::create(&files.stderr).map_err(|e| HilError::io(&files.stderr, e))?;
    let mut cmd = Command::new(avp);
    cmd.args(["run", "--quiet", "--config"])
        .arg(&files.config)
        .env("AVP_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err);
    // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        use std::os::unix::process::CommandExt;
        cmd.pre_exec(|| {
            nix::libc::prctl(nix::libc::PR_SET_PDEATHSIG, nix::libc::SIGINT);
            Ok(())
        });
    }
    cmd.spawn()
        .map_err(|e| HilError::Runtime(format!("cannot start {}: {e}", avp.display())))
}

/// Sends SIGINT (what Ctrl-C does), keeps the world running while `avp run` brakes to rest,
/// and returns its exit status; kills it after [`STOP_TIMEOUT_S`].
fn stop_avp(child: &mut Child, session: &mut Session) -> Result<ExitStatus, HilError> {
    if let Some(status) = child.try_wait().ok().flatten() {
        return Ok(status);
    }
    let pid = child.id() as nix::libc::pid_t;
    // SAFETY: kill(2) on the pid of a child we have not reaped yet.
    unsafe { nix::libc::kill(pid, nix::libc::SIGINT) };
    let asked = Instant::now();
    while asked.elapsed().as_secs_f64() < STOP_TIMEOUT_S {
        if let Some(status) = child.try_wait().ok().flatten() {
            return Ok(status);
        }
        session.pace();
    }
    let _ = child.kill();
    let _ = child.wait();
    Err(HilError::Runtime(format!(
        "avp run did not stop within {STOP_TIMEOUT_S} s of SIGINT; killed it"
    )))
}

/// The error for an `avp run` that ended before the bench stopped it.
fn exited_early(status: ExitStatus, files: &RunFiles) -> HilError {
    let why = last_line(&files.stderr).unwrap_or_else(|| "no message".into());
    HilError::Runtime(format!("avp run exited early ({status}): {why}"))
}

fn last_line(path: &Path) -> Option<String> {
    let text = std::fs::read_to_string(path).ok()?;
    text.lines()
        .rev()
        .map(str::trim)
        .find(|l| !l.is_empty())
        .map(String::from)
}

/// `avp run`'s closing line without its `avp: ` prefix.
fn last_summary(stderr: &Path) -> String {
    let text = std::fs::read_to_string(stderr).unwrap_or_default();
    text.lines()
        .rev()
        .find_map(|l| l.strip_prefix("avp: ran "))
        .map(|l| format!("ran {l}"))
        .unwrap_or_default()
}

/// Our host time minus `avp run`'s (µs): the smallest gap between a setpoint's arrival and
/// its stamp (the stamp is the host time it is for, sent at once; latency only adds).
fn clock_offset_us(received: &[Received]) -> Option<i64> {
    received
        .iter()
        .map(|r| r.at_us as i64 - r.setpoint.t_host_us as i64)
        .min()
}

/// Seconds from our host time `killed_us` to the first setpoint after which every one the
/// NUC applied has zero velocity.
fn at_rest_after(received: &[Received], killed_us: u64) -> Option<f64> {
    let after: Vec<&Received> = received.iter().filter(|r| r.at_us >= killed_us).collect();
    let moving = |r: &&Received| {
        let sp = &r.setpoint;
        vec3(sp.linear_velocity).norm() > 0.0 || vec3(sp.angular_velocity).norm() > 0.0
    };
    let first_still = match after.iter().rposition(moving) {
        Some(i) => after.get(i + 1)?,
        None => after.first()?,
    };
    Some(first_still.at_us.saturating_sub(killed_us) as f64 * 1e-6)
}

/// Click length (samples, 4 ms at 16 kHz).
const CLICK_SAMPLES: usize = 64;

/// Overwrites the end of `audio` (the samples just produced, the newest ending now) with a
/// loud, decaying broadband click; returns our host time of its first sample (µs).
fn add_click(audio: &mut [i16]) -> u64 {
    let n = CLICK_SAMPLES.min(audio.len());
    let start = audio.len() - n;
    let mut rng = 0x2545_F491u32;
    for (k, s) in audio[start..].iter_mut().enumerate() {
        rng ^= rng << 13;
        rng ^= rng >> 17;
        rng ^= rng << 5;
        let noise = (rng >> 16) as f32 / 32768.0 - 1.0;
        let env = (-(k as f32) / 16.0).exp();
        *s = (noise * env * 30_000.0) as i16;
    }
    let len_us = n as u64 * 1_000_000 / u64::from(avp_edge::SAMPLE_RATE_HZ);
    host_time::now_us().saturating_sub(len_us)
}

/// Streaming jitter between the episode's applied setpoints: median and p99 of
/// |interval − 1 ms| (ms).
fn jitter_ms(received: &[Received], ran: &Ran) -> (f64, f64) {
    let times: Vec<u64> = received
        .iter()
        .map(|r| r.at_us)
        .filter(|&t| t >= ran.started_us && t <= ran.ended_us)
        .collect();
    let mut dev: Vec<f64> = times
        .windows(2)
        .map(|w| (w[1] as f64 - w[0] as f64 - 1000.0).abs() * 1e-3)
        .collect();
    if dev.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    dev.sort_by(f64::total_cmp);
    let q = |p: f64| dev[((dev.len() - 1) as f64 * p).round() as usize];
    (q(0.5), q(0.99))
}

/// What the bench reads back from the run log.
struct RunLogSummary {
    latency_ms: Vec<f64>,
    /// Accepted chunks: (observation time, arrival time), `avp run`'s host time (s).
    chunks: Vec<(f64, f64)>,
    /// Onset frames: (their host time from the edge clock mapping, arrival), s.
    onsets: Vec<(f64, f64)>,
    /// Hold starts (with their reason) and ends (None), in order: `avp run`'s host time (s).
    holds: Vec<(f64, Option<String>)>,
}

impl RunLogSummary {
    fn new(records: &[Record]) -> Self {
        let mut out = Self {
            latency_ms: Vec::new(),
            chunks: Vec::new(),
            onsets: Vec::new(),
            holds: Vec::new(),
        };
        for record in records {
            match record {
                Record::Chunk {
                    t,
                    t_obs,
                    latency_s,
                    accepted,
                    ..
                } => {
                    out.latency_ms.push(latency_s * 1e3);
                    if *accepted {
                        out.chunks.push((*t_obs, *t));
                    }
                }
                Record::Onset { t, frame_t, .. } => out.onsets.push((*frame_t, *t)),
                Record::Hold { t, reason } => out.holds.push((*t, Some(reason.clone()))),
                Record::Resume { t } => out.holds.push((*t, None)),
                _ => {}
            }
        }
        out
    }

    /// The click at our host time `click_us` through the loop: the first onset frame stamped
    /// within 50 ms of it, then the first accepted chunk observed after that frame arrived.
    fn click_latency(&self, click_us: u64, offset_us: i64) -> Option<ClickLatency> {
        let click = (click_us as f64 - offset_us as f64) * 1e-6;
        let &(_, arrived) = self
            .onsets
            .iter()
            .find(|(frame_t, _)| (frame_t - click).abs() < 0.05)?;
        let &(_, answered) = self.chunks.iter().find(|(obs, _)| *obs >= arrived)?;
        // The next streaming cycle after the answer is the first setpoint from it.
        let cycle = 1e-3;
        Some(ClickLatency {
            to_host_ms: (arrived - click) * 1e3,
            to_setpoint_ms: (answered + cycle - click) * 1e3,
        })
    }

    /// The first hold at or after our host time `killed_us`, as (seconds after it, reason);
    /// a hold already under way at the kill (a stall just before it) counts as 0 s.
    fn first_hold_after(&self, killed_us: u64, offset_us: Option<i64>) -> Option<(f64, String)> {
        let offset = offset_us?;
        let mut holding: Option<&String> = None;
        for (t, reason) in &self.holds {
            let ours_us = t * 1e6 + offset as f64;
            let after = (ours_us - killed_us as f64) * 1e-6;
            // A millisecond of slack for the clock mapping.
            if after < -1e-3 {
                holding = reason.as_ref();
                continue;
            }
            if let Some(r) = holding {
                return Some((0.0, r.clone()));
            }
            if let Some(r) = reason {
                return Some((after.max(0.0), r.clone()));
            }
        }
        holding.map(|r| (0.0, r.clone()))
    }
}

/// Applied setpoints that break a limit: a velocity component above its limit, a finite-
/// difference acceleration or gripper rate above its limit, or a position outside the
/// workspace box.
fn limit_violations(received: &[Received], limits: &Limits, workspace: &Workspace) -> usize {
    let over = |v: f64, limit: f64| v.abs() > limit * (1.0 + LIMIT_SLACK);
    let mut count = 0;
    let mut prev: Option<&Setpoint> = None;
    for sp in received.iter().map(|r| &r.setpoint) {
        let (lin, ang) = (vec3(sp.linear_velocity), vec3(sp.angular_velocity));
        let p = vec3(sp.position);
        let mut bad = lin.iter().any(|v| over(*v, limits.translation.velocity))
            || ang.iter().any(|v| over(*v, limits.rotation.velocity))
            || (0..3).any(|i| {
                p[i] < workspace.min()[i] - WORKSPACE_SLACK_M
                    || p[i] > workspace.max()[i] + WORKSPACE_SLACK_M
            });
        if let Some(q) = prev {
            let dt = sp.t_host_us.saturating_sub(q.t_host_us) as f64 * 1e-6;
            if dt > 1e-4 {
                let acc = (lin - vec3(q.linear_velocity)) / dt;
                let alpha = (ang - vec3(q.angular_velocity)) / dt;
                let rate = f64::from(sp.gripper - q.gripper) / dt;
                bad |= acc
                    .iter()
                    .any(|a| over(*a, limits.translation.acceleration))
                    || alpha.iter().any(|a| over(*a, limits.rotation.acceleration))
                    || over(rate, limits.gripper.velocity);
            }
        }
        count += usize::from(bad);
        prev = Some(sp);
    }
    count
}

fn vec3(a: [f32; 3]) -> Vector3<f64> {
    Vector3::new(f64::from(a[0]), f64::from(a[1]), f64::from(a[2]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sp(t_us: u64, p: [f32; 3], v: [f32; 3], g: f32) -> Received {
        Received {
            at_us: t_us + 300,
            setpoint: Setpoint {
                seq: (t_us / 1000) as u32,
                t_host_us: t_us,
                position: p,
                orientation: [0.0, 0.0, 0.0, 1.0],
                linear_velocity: v,
                angular_velocity: [0.0; 3],
                gripper: g,
            },
        }
    }

    #[test]
    fn limit_checks_catch_speed_jumps_and_the_box() {
        let limits = Limits::default();
        let ws = Workspace::default();
        let ok = [
            sp(1000, [0.5, 0.0, 0.3], [0.0; 3], 0.0),
            sp(2000, [0.5, 0.0, 0.3], [0.002, 0.0, 0.0], 0.0005),
        ];
        assert_eq!(limit_violations(&ok, &limits, &ws), 0);
        let fast = [sp(1000, [0.5, 0.0, 0.3], [0.6, 0.0, 0.0], 0.0)];
        assert_eq!(limit_violations(&fast, &limits, &ws), 1);
        let jerk = [
            sp(1000, [0.5, 0.0, 0.3], [0.0; 3], 0.0),
            sp(2000, [0.5, 0.0, 0.3], [0.0, 0.1, 0.0], 0.0),
        ];
        assert_eq!(limit_violations(&jerk, &limits, &ws), 1);
        let gripper = [
            sp(1000, [0.5, 0.0, 0.3], [0.0; 3], 0.0),
            sp(2000, [0.5, 0.0, 0.3], [0.0; 3], 0.1),
        ];
        assert_eq!(limit_violations(&gripper, &limits, &ws), 1);
        let outside = [sp(1000, [0.5, 0.0, 0.9], [0.0; 3], 0.0)];
        assert_eq!(limit_violations(&outside, &limits, &ws), 1);
    }

    #[test]
    fn holds_are_mapped_onto_our_clock() {
        let received = [sp(5_000_000, [0.5, 0.0, 0.3], [0.0; 3], 0.0)];
        let offset = clock_offset_us(&received);
        assert_eq!(offset, Some(300));
        let log = RunLogSummary {
            latency_ms: vec![],
            chunks: vec![],
            onsets: vec![],
            holds: vec![
                (4.0, Some("stop".into())),
                (4.5, None),
                (6.05, Some("audio stale for 200 ms".into())),
            ],
        };
        let (after, why) = log.first_hold_after(6_000_000, offset).unwrap();
        assert!((after - 0.0503).abs() < 1e-9, "{after}");
        assert!(why.starts_with("audio stale"));
        // Still holding from 4 s at a kill at 4.2 s: held at once.
        let (after, why) = log.first_hold_after(4_200_000, offset).unwrap();
        assert_eq!((after, why.as_str()), (0.0, "stop"));
    }

    #[test]
    fn the_summary_reads_what_the_run_log_writer_wrote() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.jsonl");
        let mut log = run_log::RunLog::create(&path).unwrap();
        let chunk = |t: f64, t_obs: f64, accepted: bool| Record::Chunk {
            t,
            id: 1,
            t_obs,
            latency_s: t - t_obs,
            late: false,
            accepted,
            dropped_stale: 0,
            error: (!accepted).then(|| "not finite".into()),
            actions: vec![],
        };
        log.record(Record::Onset {
            t: 6.012,
            frame_t: 6.001,
            seq: 600,
            strength: Some(9.0),
        });
        log.record(chunk(6.03, 6.005, true));
        log.record(chunk(6.08, 6.02, false));
        log.record(chunk(6.1, 6.05, true));
        log.record(Record::Hold {
            t: 6.2,
            reason: "stop".into(),
        });
        log.record(Record::Resume { t: 6.4 });
        drop(log);
        let contents = run_log::read(&path).unwrap();
        assert_eq!(contents.cut_off, None);
        let log = RunLogSummary::new(&contents.records);
        let ms: Vec<f64> = log.latency_ms.iter().map(|l| l.round()).collect();
        assert_eq!(ms, [25.0, 60.0, 50.0]);
        assert_eq!(log.chunks, [(6.005, 6.03), (6.05, 6.1)], "accepted only");
        assert_eq!(log.onsets, [(6.001, 6.012)]);
        assert_eq!(log.holds, [(6.2, Some("stop".into())), (6.4, None)]);
        // A click at 6.0 s: heard 12 ms later, answered by the first chunk observed after.
        let c = log.click_latency(6_000_000, 0).unwrap();
        assert!((c.to_host_ms - 12.0).abs() < 1e-6, "{c:?}");
        assert!((c.to_setpoint_ms - 101.0).abs() < 1e-6, "{c:?}");
    }

    #[test]
    fn rest_is_the_last_move_after_the_kill() {
        let moving = [0.01, 0.0, 0.0];
        let received = [
            sp(1000, [0.5, 0.0, 0.3], moving, 0.0),
            sp(2000, [0.5, 0.0, 0.3], moving, 0.0),
            sp(3000, [0.5, 0.0, 0.3], [0.0; 3], 0.0),
            sp(4000, [0.5, 0.0, 0.3], moving, 0.0),
            sp(5000, [0.5, 0.0, 0.3], [0.0; 3], 0.0),
            sp(6000, [0.5, 0.0, 0.3], [0.0; 3], 0.0),
        ];
        let still = at_rest_after(&received, 1500).unwrap();
        assert!((still - 0.0038).abs() < 1e-9, "{still}");
        assert_eq!(at_rest_after(&received, 9000), None);
    }

    #[test]
    fn bad_options_are_refused() {
        let mut opts = RealtimeOptions::new("/tmp/x");
        opts.max_s = Some(-1.0);
        assert!(matches!(
            episode_limit(TaskKind::Pour, &opts),
            Err(HilError::BadInput(_))
        ));
        opts.max_s = Some(5.0);
        opts.watchdog_kill = Some(Kill::Nuc { at_s: 7.0 });
        assert!(matches!(
            episode_limit(TaskKind::Pour, &opts),
            Err(HilError::BadInput(_))
        ));
        opts.watchdog_kill = Some(Kill::Mcu { at_s: 2.0 });
        assert_eq!(episode_limit(TaskKind::Pour, &opts).unwrap(), 5.0);
    }

    #[test]
    fn every_episode_seed_gives_a_noise_seed_that_avp_run_reads() {
        // The seed that stopped `eval --realtime` at its second episode, and the extremes.
        for seed in [0, 11_337_970_468_298_749_807, u64::MAX] {
            let spec = EpisodeSpec {
                task: TaskKind::Pour,
                container: crate::sim::container::ContainerId::I,
                seed,
            };
            let noise = noise_seed(&spec);
            let text = format!("[policy]\ncheckpoint = \"p\"\nseed = {noise}\n");
            let cfg = avp_host::run::RunConfig::parse(&text, "robot.toml", Path::new("."))
                .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
            assert_eq!(cfg.policy.map(|p| p.seed), Some(noise));
        }
    }
}
