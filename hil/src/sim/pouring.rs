//! The pouring task: the hand holds a source cup whose remaining volume is random and unseen;
//! tilting it past the angle where its surface reaches the lip makes it pour (weir flow over the
//! lip); the stream falls into the target container, whose air column (height above the liquid)
//! is the metric. Overflow is a spill.
//!
//! Sound: turbulent stream noise shaped by the air column's quarter-wave resonance (and its
//! third harmonic), so the pitch rises as the container fills; splashes; the wall's ring; room
//! noise. Vision: the source cup is opaque, clear water returns no depth and the container's
//! mouth returns nothing, so the level is not visible.

use std::f64::consts::PI;
use std::sync::OnceLock;

use avp_host::point_cloud::WorkspaceBox;
use nalgebra::{UnitQuaternion, Vector2, Vector3};

use crate::sim::acoustics::{Biquad, Bursts, Mode, OnePole, Room};
use crate::sim::camera::Shape;
use crate::sim::container::{Container, ContainerId, WALL};
use crate::sim::pose::{tool_down, Pose};
use crate::sim::rng::SimRng;
use crate::sim::robot::Robot;
use crate::sim::task::{Outcome, Privileged, Task, TaskKind};

/// The source cup held by the hand: a cylinder, gripped on its axis at `GRIP` above the bottom.
pub mod source {
    /// Inner radius (m).
    pub const RADIUS: f64 = 0.045;
    /// Inner height (m).
    pub const HEIGHT: f64 = 0.15;
    /// Height of the grip point (the end effector) above the bottom (m).
    pub const GRIP: f64 = 0.09;
    /// Range of the unseen initial volume (m³): 500–700 mL.
    pub const VOLUME_RANGE: (f64, f64) = (500e-6, 700e-6);
}

/// Weir coefficient: Q = C · h^1.5 with h the equivalent head over the lip
/// ((2/3) · 0.6 · 3 cm · √(2g) ≈ 0.053 m^1.5/s: 53 mL/s at 1 cm head).
pub const FLOW_COEFF: f64 = 0.0532;
/// Initial liquid height in every target container (m): identical starting air column.
pub const INITIAL_LEVEL: f64 = 0.01;
/// Where the target container stands (m, base frame), before the per-episode offset.
pub const CUP_NOMINAL: [f64; 2] = [0.55, 0.0];
/// Per-episode placement offset of the container (± m per axis).
pub const CUP_JITTER: f64 = 0.01;
/// Gravity (m/s²).
const G: f64 = 9.81;
/// Flow used to normalise sound levels (m³/s): 40 mL/s.
const FLOW_REF: f64 = 40e-6;

/// Rotation of the end effector for a tilt: the source cup's axis is R_x(tilt)·z, the hand
/// frame is `tool_down()` at tilt 0.
pub fn pour_rotation(tilt: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tilt) * tool_down()
}

/// The source cup's axis (unit, base frame) for an end-effector rotation.
pub fn source_axis(rotation: &UnitQuaternion<f64>) -> Vector3<f64> {
    rotation * Vector3::new(0.0, 0.0, -1.0)
}

/// Tilt (rad) of the source cup from vertical for an end-effector rotation: the cup's axis is
/// the hand's −z, so this is the host's tilt of the tool from vertical (what `avp run --plot`
/// draws from the setpoints).
pub fn tilt_of(rotation: &UnitQuaternion<f64>) -> f64 {
    avp_host::motion::rotation::tilt_from_vertical(rotation)
}

/// Offset (base frame) from the end effector to the pouring lip.
pub fn lip_offset(rotation: &UnitQuaternion<f64>) -> Vector3<f64> {
    rotation * Vector3::new(0.0, source::RADIUS, -(source::HEIGHT - source::GRIP))
}

/// The end-effector pose that puts the lip at `lip` with tilt `tilt` (hand closed).
pub fn pose_for_lip(lip: Vector3<f64>, tilt: f64) -> Pose {
    let r = pour_rotation(tilt);
    Pose::new(lip - lip_offset(&r), r, 1.0)
}

/// Area of the part of a disc of radius `r` beyond the chord at signed distance `u0`.
fn segment_area(r: f64, u0: f64) -> f64 {
    if u0 >= r {
        0.0
    } else if u0 <= -r {
        PI * r * r
    } else {
        r * r * (u0 / r).acos() - u0 * (r * r - u0 * u0).sqrt()
    }
}

/// Volume (m³) the source cup holds below its lip at tilt `phi`, by integration over its axis.
fn hold_volume_exact(phi: f64) -> f64 {
    let (r, h) = (source::RADIUS, source::HEIGHT);
    let full = PI * r * r * h;
    if phi <= 1e-9 {
        return full;
    }
    let (s, c) = phi.sin_cos();
    let h_lip = h * c - r * s;
    let n = 400;
    let ds = h / n as f64;
    (0..n)
        .map(|i| {
            let z = (i as f64 + 0.5) * ds;
            segment_area(r, (z * c - h_lip) / s) * ds
        })
        .sum()
}

const HOLD_STEPS: usize = 1800;
const HOLD_MAX_TILT: f64 = PI;

fn hold_table() -> &'static [f64] {
    static TABLE: OnceLock<Vec<f64>> = OnceLock::new();
    TABLE.get_or_init(|| {
        (0..=HOLD_STEPS)
            .map(|i| hold_volume_exact(HOLD_MAX_TILT * i as f64 / HOLD_STEPS as f64))
            .collect()
    })
}

/// Volume (m³) the source cup holds below its lip at tilt `phi` (table, linear interpolation;
/// decreasing in `phi`).
pub fn hold_volume(phi: f64) -> f64 {
    let t = hold_table();
    let x = (phi.clamp(0.0, HOLD_MAX_TILT) / HOLD_MAX_TILT) * HOLD_STEPS as f64;
    let i = (x.floor() as usize).min(HOLD_STEPS - 1);
    let f = x - i as f64;
    t[i] * (1.0 - f) + t[i + 1] * f
}

/// The tilt at which a source cup holding `volume` starts to pour.
pub fn onset_tilt(volume: f64) -> f64 {
    let (mut lo, mut hi) = (0.0, HOLD_MAX_TILT);
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        if hold_volume(mid) > volume {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Outflow (m³/s) for an excess volume above the lip (equivalent head = excess / section).
pub fn weir_flow(excess: f64, coeff: f64) -> f64 {
    if excess <= 0.0 {
        return 0.0;
    }
    let head = excess / (PI * source::RADIUS * source::RADIUS);
    coeff * head.powf(1.5)
}

/// What the pouring expert may know.
#[derive(Debug, Clone, Copy)]
pub struct PourState {
    pub container: Container,
    /// Container centre on the table (m).
    pub cup_xy: [f64; 2],
    /// Liquid left in the source cup (m³).
    pub source_volume: f64,
    /// Tilt of the source cup (rad).
    pub tilt: f64,
    /// Liquid above the lip (m³): what pours out if the tilt is held.
    pub excess: f64,
    /// Outflow at the lip (m³/s).
    pub flow_out: f64,
    /// Liquid falling between the lip and the container (m³).
    pub in_flight: f64,
    /// Liquid in the container (m³).
    pub cup_volume: f64,
    /// Air column (m).
    pub air_column: f64,
    /// Volume spilled so far (m³).
    pub spilled: f64,
    /// Weir coefficient of this episode.
    pub flow_coeff: f64,
}

/// The outcome of a pouring episode.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PourOutcome {
    /// Final air column (m); lower is better.
    pub air_column_m: f64,
    /// Liquid that ended outside the container (m³).
    pub spilled_m3: f64,
    /// True when the container overflowed or the stream missed it (more than 1 mL).
    pub spilled: bool,
    /// Volume poured into the container (m³).
    pub poured_m3: f64,
    /// The air column before pouring (m): what pouring nothing leaves, the worst score an
    /// unspilled pour can have.
    pub initial_air_column_m: f64,
    /// Area of the container's mouth (m²), to express a spilled volume as a height.
    pub mouth_area_m2: f64,
}

/// Landing slots of liquid in flight (one per physics tick).
const FLIGHT_SLOTS: usize = 1024;

/// The simulated pouring task.
pub struct Pouring {
    container: Container,
    cup_xy: Vector2<f64>,
    source_volume: f64,
    flow_coeff: f64,
    cup_volume: f64,
    initial_cup_volume: f64,
    spilled: f64,
    /// Liquid landing at future ticks: (into the cup, beside it).
    flight: Vec<(f64, f64)>,
    tick: usize,
    tilt: f64,
    excess: f64,
    flow_out: f64,
    /// Flow arriving at the surface during the last tick (m³/s), and beside the cup.
    flow_in: f64,
    flow_miss: f64,
    start: Pose,
    sound: PourSound,
}

impl Pouring {
    /// A new episode: container `id`, everything random drawn from `seed`.
    pub fn new(id: ContainerId, seed: u64) -> Self {
        let mut rng = SimRng::fork(seed, 10);
        let container = id.spec();
        let cup_xy = Vector2::new(
            CUP_NOMINAL[0] + rng.range(-CUP_JITTER, CUP_JITTER),
            CUP_NOMINAL[1] + rng.range(-CUP_JITTER, CUP_JITTER),
        );
        let source_volume = rng.range(source::VOLUME_RANGE.0, source::VOLUME_RANGE.1);
        let flow_coeff = FLOW_COEFF * rng.range(0.85, 1.15);
        let initial_cup_volume = container.volume_below(INITIAL_LEVEL);
        // The hand starts upright beside and above the container.
        let lip = Vector3::new(
            CUP_NOMINAL[0] + rng.range(-0.03, 0.03),
            0.14 + rng.range(-0.03, 0.03),
            0.26,
        );
        let start = pose_for_lip(lip, 0.0);
        Self {
            container,
            cup_xy,
            source_volume,
            flow_coeff,
            cup_volume: initial_cup_volume,
            initial_cup_volume,
            spilled: 0.0,
            flight: vec![(0.0, 0.0); FLIGHT_SLOTS],
            tick: 0,
            tilt: 0.0,
            excess: 0.0,
            flow_out: 0.0,
            flow_in: 0.0,
            flow_miss: 0.0,
            start,
            sound: PourSound::new(&container, SimRng::fork(seed, 11)),
        }
    }

    fn air_column(&self) -> f64 {
        self.container.air_column(self.cup_volume)
    }

    fn in_flight(&self) -> f64 {
        self.flight.iter().map(|(a, b)| a + b).sum()
    }

    /// Sends this tick's outflow from the lip on its way down.
    fn launch(&mut self, lip: Vector3<f64>, volume: f64) {
        if volume <= 0.0 {
            return;
        }
        let level = self.container.level_for_volume(self.cup_volume);
        let fall = (lip.z - level).max(0.0);
        let delay = ((2.0 * fall / G).sqrt() * 1000.0).round() as usize + 15;
        let slot = (self.tick + delay.min(FLIGHT_SLOTS - 1)) % FLIGHT_SLOTS;
        let d = (Vector2::new(lip.x, lip.y) - self.cup_xy).norm();
        let inside = d < self.container.r_top - 0.004;
        let cell = &mut self.flight[slot];
        if inside {
            cell.0 += volume;
        } else {
            cell.1 += volume;
        }
    }

    /// Lands what arrives at this tick.
    fn land(&mut self, dt: f64) {
        let slot = self.tick % FLIGHT_SLOTS;
        let (into, beside) = std::mem::take(&mut self.flight[slot]);
        self.flow_in = into / dt;
        self.flow_miss = beside / dt;
        self.spilled += beside;
        self.cup_volume += into;
        let cap = self.container.capacity();
        if self.cup_volume > cap {
            self.flow_miss += (self.cup_volume - cap) / dt;
            self.spilled += self.cup_volume - cap;
            self.cup_volume = cap;
        }
    }
}

impl Task for Pouring {
    fn kind(&self) -> TaskKind {
        TaskKind::Pour
    }

    fn start_pose(&self) -> Pose {
        self.start
    }

    fn workspace(&self) -> WorkspaceBox {
        WorkspaceBox {
            min: [0.38, -0.14, -0.01],
            max: [0.72, 0.30, 0.40],
        }
    }

    fn tick(&mut self, robot: &mut Robot, dt: f64) {
        let pose = robot.pose();
        self.tilt = tilt_of(&pose.orientation);
        // The lowest rim point is the lip only while the cup tilts towards −y, as it does here.
        let lip = pose.position + lip_offset(&pose.orientation);
        self.excess = self.source_volume - hold_volume(self.tilt);
        self.flow_out = weir_flow(self.excess, self.flow_coeff).min(self.source_volume / dt);
        let out = self.flow_out * dt;
        self.source_volume -= out;
        self.launch(lip, out);
        self.land(dt);
        self.tick += 1;
    }

    fn sound(&mut self, _robot: &Robot, out: &mut [f32]) {
        let l = self.air_column();
        self.sound
            .render(&self.container, l, self.flow_in, self.flow_miss, out);
    }

    fn scene(&self, robot: &Robot, shapes: &mut Vec<Shape>) {
        let c = &self.container;
        shapes.push(Shape::Table { z: 0.0 });
        shapes.push(Shape::Vessel {
            base: Vector3::new(self.cup_xy.x, self.cup_xy.y, 0.0),
            r0: c.r_bottom,
            r1: c.r_top,
            height: c.height,
            wall: WALL,
        });
        let pose = robot.pose();
        let axis = source_axis(&pose.orientation);
        let bottom = pose.position - axis * source::GRIP;
        shapes.push(Shape::Solid {
            base: bottom,
            axis,
            r0: source::RADIUS + WALL,
            r1: source::RADIUS + WALL,
            height: source::HEIGHT,
        });
        // The hand: a block gripping the cup from the +y side.
        let hand_center =
            pose.position + pose.orientation * Vector3::new(0.0, -(source::RADIUS + 0.03), 0.0);
        shapes.push(Shape::Box {
            center: hand_center,
            half: Vector3::new(0.04, 0.03, 0.05),
            rotation: pose.orientation,
        });
    }

    fn privileged(&self) -> Privileged {
        Privileged::Pour(PourState {
            container: self.container,
            cup_xy: [self.cup_xy.x, self.cup_xy.y],
            source_volume: self.source_volume,
            tilt: self.tilt,
            excess: self.excess.max(0.0),
            flow_out: self.flow_out,
            in_flight: self.in_flight(),
            cup_volume: self.cup_volume,
            air_column: self.air_column(),
            spilled: self.spilled,
            flow_coeff: self.flow_coeff,
        })
    }

    fn outcome(&self) -> Outcome {
        Outcome::Pour(PourOutcome {
            air_column_m: self.air_column(),
            spilled_m3: self.spilled,
            spilled: self.spilled > 1e-6,
            poured_m3: self.cup_volume - self.initial_cup_volume,
            initial_air_column_m: self.container.air_column(self.initial_cup_volume),
            mouth_area_m2: PI * self.container.r_top * self.container.r_top,
        })
    }

    fn trace_value(&self) -> f64 {
        self.air_column()
    }
}

/// The pouring sound alone, for a steady state: `seconds` of audio (16 kHz, i16) of a stream of
/// `flow` m³/s falling into container `id` whose air column is held at `air_column` m.
/// Used to check what the edge features make of the resonance.
pub fn steady_pour_audio(
    id: ContainerId,
    air_column: f64,
    flow: f64,
    seconds: f64,
    seed: u64,
) -> Vec<i16> {
    let c = id.spec();
    let mut sound = PourSound::new(&c, SimRng::fork(seed, 11));
    let ticks = (seconds * 1000.0).round() as usize;
    let mut out = Vec::with_capacity(ticks * crate::sim::world::SAMPLES_PER_TICK);
    let mut buf = [0.0f32; crate::sim::world::SAMPLES_PER_TICK];
    for _ in 0..ticks {
        sound.render(&c, air_column, flow, 0.0, &mut buf);
        out.extend(buf.iter().map(|&x| crate::sim::acoustics::to_i16(x)));
    }
    out
}

/// The pouring soundscape.
struct PourSound {
    res1: Biquad,
    res3: Biquad,
    broadband: Biquad,
    splash: Bursts,
    table: Bursts,
    wall: Mode,
    room: Room,
    env: OnePole,
    miss_env: OnePole,
    gain: f32,
    flowing: bool,
    rng: SimRng,
}

impl PourSound {
    fn new(c: &Container, mut rng: SimRng) -> Self {
        let (wf, wt) = c.material.wall_mode();
        let room_level = rng.range(0.002, 0.004) as f32;
        let gain = rng.range(0.8, 1.0) as f32;
        Self {
            res1: Biquad::bandpass(600.0, c.material.resonance_q()),
            res3: Biquad::bandpass(1800.0, c.material.resonance_q()),
            broadband: Biquad::highpass(300.0),
            splash: Bursts::new(SimRng::new(rng.next_u64())),
            table: Bursts::new(SimRng::new(rng.next_u64())),
            wall: Mode::new(wf, wt),
            room: Room::new(room_level, SimRng::new(rng.next_u64())),
            env: OnePole::new(8.0),
            miss_env: OnePole::new(8.0),
            gain,
            flowing: false,
            rng,
        }
    }

    fn render(
        &mut self,
        c: &Container,
        air_column: f64,
        flow_in: f64,
        flow_miss: f64,
        out: &mut [f32],
    ) {
        let f1 = c.resonance_hz(air_column) as f32;
        let q = c.material.resonance_q();
        self.res1.set_bandpass(f1, q);
        self.res3.set_bandpass(3.0 * f1, q * 1.5);
        // Band-passed white noise has power ∝ bandwidth f/Q: normalise so the level does not
        // follow the pitch.
        let norm1 = (2000.0 * q / f1).sqrt();
        let norm3 = (2000.0 * q * 1.5 / (3.0 * f1)).sqrt();
        let rel = (flow_in / FLOW_REF).max(0.0) as f32;
        let miss = (flow_miss / FLOW_REF).max(0.0) as f32;
        let dt = out.len() as f64 / crate::sim::acoustics::SAMPLE_RATE as f64;
        self.maybe_splash(rel, miss, dt);
        for s in out.iter_mut() {
            let a = self.env.process(rel.powf(0.6));
            let m = self.miss_env.process(miss.powf(0.6));
            let w = self.rng.white();
            let stream = 0.05 * norm1 * self.res1.process(w)
                + 0.02 * norm3 * self.res3.process(w)
                + 0.015 * self.broadband.process(w);
            let table = 0.03 * m * self.broadband.process(self.rng.white());
            *s = self.gain
                * (a * stream
                    + table
                    + self.splash.sample()
                    + self.table.sample()
                    + self.wall.sample())
                + self.room.sample();
        }
    }

    fn maybe_splash(&mut self, rel: f32, miss: f32, dt: f64) {
        let r = &mut self.rng;
        let starting = rel > 0.05 && !self.flowing;
        self.flowing = rel > 0.02;
        if starting {
            self.splash.trigger(0.25, 2000.0, 0.8, 0.03);
            self.wall.strike(0.04);
            return;
        }
        let rate = 6.0 * (rel as f64).sqrt();
        if rel > 0.02 && r.chance(rate * dt) {
            let a = (0.04 + 0.08 * r.uniform()) as f32 * rel.sqrt().min(1.5);
            let f = r.range(900.0, 4500.0) as f32;
            self.splash.trigger(a, f, 1.2, r.range(0.004, 0.012) as f32);
            self.wall.strike(0.2 * a);
        }
        if miss > 0.02 && r.chance(10.0 * dt) {
            self.table.trigger(
                0.1 * miss.sqrt().min(1.5),
                r.range(400.0, 2500.0) as f32,
                0.7,
                0.02,
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hold_volume_is_monotone_and_bounded() {
        let full = PI * source::RADIUS.powi(2) * source::HEIGHT;
        assert!((hold_volume(0.0) - full).abs() < 1e-9);
        let mut last = f64::INFINITY;
        for i in 0..=180 {
            let v = hold_volume((i as f64).to_radians());
            assert!(v <= last + 1e-12);
            last = v;
        }
        assert!(hold_volume(PI) < 1e-9);
        // Small tilt: the plane cuts only the side wall, V = π r² (H − r tan φ).
        let phi = 0.2f64;
        let want = PI * source::RADIUS.powi(2) * (source::HEIGHT - source::RADIUS * phi.tan());
        assert!(
            (hold_volume_exact(phi) - want).abs() < 1e-8,
            "{} {want}",
            hold_volume_exact(phi)
        );
    }

    #[test]
    fn onset_tilt_depends_on_volume() {
        let (lo, hi) = source::VOLUME_RANGE;
        let a = onset_tilt(hi).to_degrees();
        let b = onset_tilt(lo).to_degrees();
        assert!(a < b && b - a > 8.0, "{a} {b}");
        assert!((hold_volume(onset_tilt(lo)) - lo).abs() < 1e-9);
    }

    #[test]
    fn pose_round_trip() {
        let p = pose_for_lip(Vector3::new(0.55, 0.02, 0.17), 0.8);
        assert!((tilt_of(&p.orientation) - 0.8).abs() < 1e-12);
        let lip = p.position + lip_offset(&p.orientation);
        assert!((lip - Vector3::new(0.55, 0.02, 0.17)).norm() < 1e-12);
    }
}
