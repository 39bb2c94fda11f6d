//! The stepping world: robot, task, microphone and edge front end, camera. Physics runs at
//! 1 kHz, audio at 16 kHz (16 samples per tick) through the edge front end exactly as on the
//! MCU, and the camera renders on demand. A controller (or, in a real-time episode, the
//! emulated NUC) sets the end-effector target; [`World::step`] advances time.

use avp_edge::quant::onset_strength_from_u16;
use avp_edge::{FrontEnd, HOP_LEN, N_MELS};

use crate::sim::acoustics::{to_i16, OnePole};
use crate::sim::cabinet::Cabinet;
use crate::sim::camera::{Camera, Shape};
use crate::sim::container::ContainerId;
use crate::sim::pose::Pose;
use crate::sim::pouring::Pouring;
use crate::sim::rng::SimRng;
use crate::sim::robot::Robot;
use crate::sim::task::{Outcome, Privileged, Task, TaskKind};

/// Physics rate (Hz).
pub const PHYSICS_HZ: u32 = 1000;
/// Audio samples per physics tick.
pub const SAMPLES_PER_TICK: usize = (avp_edge::SAMPLE_RATE_HZ / PHYSICS_HZ) as usize;
/// Control rate (Hz) of observations and actions.
pub const CONTROL_HZ: u32 = 10;
/// Physics ticks per control step.
pub const TICKS_PER_STEP: u32 = PHYSICS_HZ / CONTROL_HZ;
/// Wire frames (hops) per control step.
pub const FRAMES_PER_STEP: usize = 10;
/// Audio simulated before t = 0 so the front end's frames and onset history are primed.
pub const PREROLL_S: f64 = 0.5;

/// The audio of one control step as the host receives it from the wire.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepAudio {
    /// Quantised log-Mel frames (u8 codes), oldest first.
    pub mel_q: [[u8; N_MELS]; FRAMES_PER_STEP],
    /// Onset flags.
    pub onset: [bool; FRAMES_PER_STEP],
    /// Onset strengths (dB) as decoded from the wire's u16 codes.
    pub onset_strength: [f32; FRAMES_PER_STEP],
}

impl Default for StepAudio {
    fn default() -> Self {
        Self {
            mel_q: [[0; N_MELS]; FRAMES_PER_STEP],
            onset: [false; FRAMES_PER_STEP],
            onset_strength: [0.0; FRAMES_PER_STEP],
        }
    }
}

/// What every controller (and the learned policy) sees at a control step.
#[derive(Debug, Clone)]
pub struct Observation {
    /// Control step number (0 at the start of the episode).
    pub step: usize,
    /// Time since the start of the episode (s).
    pub time_s: f64,
    /// Measured end-effector state in the 10-D layout.
    pub state: [f32; 10],
    /// The point cloud (N points, base frame, m).
    pub point_cloud: Vec<[f32; 3]>,
    /// The ten wire frames received since the previous step.
    pub audio: StepAudio,
}

/// The episode to simulate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeSpec {
    pub task: TaskKind,
    /// The target container (pouring only; ignored for the cabinet).
    pub container: ContainerId,
    pub seed: u64,
}

/// The simulated world.
pub struct World {
    spec: EpisodeSpec,
    task: Box<dyn Task>,
    robot: Robot,
    camera: Camera,
    front_end: FrontEnd,
    hop: Vec<i16>,
    frames: Vec<avp_edge::Features>,
    tick_audio: [f32; SAMPLES_PER_TICK],
    motor: MotorNoise,
    ticks: u64,
    n_points: usize,
    shapes: Vec<Shape>,
    /// Every audio sample produced since t = 0, when recording is on.
    recorded: Option<Vec<i16>>,
}

impl World {
    /// A world for `spec` whose clouds have `n_points` points, primed with [`PREROLL_S`] of
    /// audio (robot at rest at the task's start pose).
    pub fn new(spec: EpisodeSpec, n_points: usize) -> Self {
        let task: Box<dyn Task> = match spec.task {
            TaskKind::Pour => Box::new(Pouring::new(spec.container, spec.seed)),
            TaskKind::Cabinet => Box::new(Cabinet::new(spec.seed)),
        };
        let robot = Robot::new(task.start_pose(), SimRng::fork(spec.seed, 1));
        let camera = Camera::new(task.workspace(), SimRng::fork(spec.seed, 2));
        let mut world = Self {
            spec,
            task,
            robot,
            camera,
            front_end: FrontEnd::new(),
            hop: Vec::with_capacity(HOP_LEN),
            frames: Vec::with_capacity(FRAMES_PER_STEP * 2),
            tick_audio: [0.0; SAMPLES_PER_TICK],
            motor: MotorNoise::new(SimRng::fork(spec.seed, 3)),
            ticks: 0,
            n_points,
            shapes: Vec::new(),
            recorded: None,
        };
        let preroll = (PREROLL_S * PHYSICS_HZ as f64) as u64;
        for _ in 0..preroll {
            world.tick();
        }
        world.ticks = 0;
        // Keep only the last step's frames, as if the stream had been running.
        let keep = world.frames.len().saturating_sub(FRAMES_PER_STEP);
        world.frames.drain(..keep);
        world
    }

    /// The episode being simulated.
    pub fn spec(&self) -> EpisodeSpec {
        self.spec
    }

    /// Keeps every audio sample from now on (for tests and renders).
    pub fn record_audio(&mut self) {
        self.recorded = Some(Vec::new());
    }

    /// The recorded audio (16 kHz).
    pub fn recorded_audio(&self) -> &[i16] {
        self.recorded.as_deref().unwrap_or(&[])
    }

    /// Sets the end-effector target (the policy's action, or a NUC setpoint).
    pub fn set_target(&mut self, target: Pose) {
        self.robot.set_target(target);
    }

    /// The end-effector target last set (the commanded pose).
    pub fn target(&self) -> Pose {
        self.robot.target()
    }

    /// Advances time by `dt` seconds (rounded to whole 1 ms ticks).
    pub fn step(&mut self, dt: f64) {
        let n = (dt * PHYSICS_HZ as f64).round().max(0.0) as u64;
        for _ in 0..n {
            self.tick();
        }
    }

    fn tick(&mut self) {
        let dt = 1.0 / PHYSICS_HZ as f64;
        self.robot.tick(dt);
        self.task.tick(&mut self.robot, dt);
        self.task.sound(&self.robot, &mut self.tick_audio);
        let speed = self.robot.velocity().norm() as f32;
        for i in 0..SAMPLES_PER_TICK {
            let x = to_i16(self.tick_audio[i] + self.motor.next(speed));
            self.hop.push(x);
            if let Some(r) = self.recorded.as_mut() {
                r.push(x);
            }
        }
        if self.hop.len() == HOP_LEN {
            let mut hop = [0i16; HOP_LEN];
            hop.copy_from_slice(&self.hop);
            self.hop.clear();
            if let Some(f) = self.front_end.push_hop(&hop) {
                self.frames.push(f);
            }
        }
        self.ticks += 1;
    }

    /// Time since t = 0 (s).
    pub fn time_s(&self) -> f64 {
        self.ticks as f64 / PHYSICS_HZ as f64
    }

    /// The measured robot state.
    pub fn measured_state(&mut self) -> Pose {
        self.robot.measured()
    }

    /// The newest measured state handed out, without drawing its noise (so reading it does not
    /// change the episode).
    pub fn last_measured_state(&self) -> Pose {
        self.robot.last_measured()
    }

    /// The true robot pose.
    pub fn robot_pose(&self) -> Pose {
        self.robot.pose()
    }

    /// A camera frame through the host's preprocessing.
    pub fn point_cloud(&mut self) -> Vec<[f32; 3]> {
        self.shapes.clear();
        self.task.scene(&self.robot, &mut self.shapes);
        self.camera.point_cloud(&self.shapes, self.n_points)
    }

    /// The wire frames produced since the last call (at most the newest ten; zero-padded at the
    /// front if fewer arrived).
    pub fn take_audio(&mut self) -> StepAudio {
        let mut a = StepAudio::default();
        let n = self.frames.len().min(FRAMES_PER_STEP);
        let start = self.frames.len() - n;
        for (k, f) in self.frames[start..].iter().enumerate() {
            let slot = FRAMES_PER_STEP - n + k;
            a.mel_q[slot] = f.mel_q;
            a.onset[slot] = f.onset;
            a.onset_strength[slot] = onset_strength_from_u16(f.onset_strength_q);
        }
        self.frames.clear();
        a
    }

    /// The front end's frames since the last call, oldest first (the live stream, frame by
    /// frame, for the host's controller).
    pub fn take_frames(&mut self) -> Vec<avp_edge::Features> {
        std::mem::take(&mut self.frames)
    }

    /// The task's workspace (what the camera crops to).
    pub fn workspace(&self) -> avp_host::point_cloud::WorkspaceBox {
        self.task.workspace()
    }

    /// Everything a controller sees now (consumes the audio frames since the last call).
    pub fn observe(&mut self, step: usize) -> Observation {
        Observation {
            step,
            time_s: self.time_s(),
            state: self.measured_state().to_vec10(),
            point_cloud: self.point_cloud(),
            audio: self.take_audio(),
        }
    }

    /// The privileged state.
    pub fn privileged(&self) -> Privileged {
        self.task.privileged()
    }

    /// The outcome if the episode ended now.
    pub fn outcome(&self) -> Outcome {
        self.task.outcome()
    }

    /// The decisive state now (air column in m, or door angle in rad).
    pub fn trace_value(&self) -> f64 {
        self.task.trace_value()
    }
}

/// The arm's motors: a low rumble that grows with end-effector speed.
struct MotorNoise {
    lp: OnePole,
    env: OnePole,
    rng: SimRng,
}

impl MotorNoise {
    fn new(rng: SimRng) -> Self {
        Self {
            lp: OnePole::new(250.0),
            env: OnePole::new(10.0),
            rng,
        }
    }

    #[inline]
    fn next(&mut self, speed: f32) -> f32 {
        let e = self.env.process((speed * 0.05).min(0.03));
        e * self.lp.process(self.rng.white()) * 3.0
    }
}
