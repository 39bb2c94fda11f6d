//! The cabinet task: the gripper holds the handle of a hinged door, pulls it open along its arc
//! and closes it again. Closing needs a push through the door seal until the latch engages (a
//! click); the closed position is outside the camera's view. Pushing on after the latch, or
//! pulling too hard, slides and turns the cabinet on its circular base (friction limit surface).
//!
//! Why closing needs the click, as on a real cabinet: the seal is a gasket, soft until squeezed
//! nearly flat and stiff after, so a pushed door stalls at the gasket's knee — before it is
//! latched. The strike sits a cabinet-specific push further on (from the bolt's 1 N to 5 N and
//! more past the stall), and the bolt's catch is a brief newton on top of the seal's force.
//! What the arm feels does not say when the door latched; a closer without hearing has to
//! push until the cabinet itself gives. The base is a 4 kg rigid body on Coulomb friction, so
//! that give costs what it would on a desk.
//!
//! Metric (the paper's Eq. for the cabinet task, lower is better):
//! S = 0.3·d_slide + 0.3·d_disp + 0.4·θ_rot with d_slide the remaining opening of the door at
//! its free edge (arc length, **cm**), d_disp the translation of the base's centre (**cm**) and
//! θ_rot its rotation (**degrees**).
//!
//! Frames: the cabinet's own frame has x pointing away from the robot, the door in the plane
//! x = −DEPTH/2 when closed, hinged at y = +WIDTH/2; θ > 0 opens it towards the robot.

use std::f64::consts::PI;

use avp_host::point_cloud::WorkspaceBox;
use nalgebra::{UnitQuaternion, Vector2, Vector3};

use crate::sim::acoustics::{Biquad, Bursts, Mode, OnePole, Room};
use crate::sim::camera::Shape;
use crate::sim::pose::{tool_down, Pose};
use crate::sim::rng::SimRng;
use crate::sim::robot::Robot;
use crate::sim::task::{Outcome, Privileged, Task, TaskKind};

/// Geometry and nominal placement of the cabinet.
pub mod geometry {
    /// Nominal centre of the circular base on the table (m).
    pub const BASE_NOMINAL: [f64; 2] = [0.64, 0.04];
    /// Placement jitter of the base centre (± m per axis) and yaw (± rad).
    pub const PLACE_JITTER: f64 = 0.01;
    pub const YAW_JITTER: f64 = 0.05;
    /// Radius of the circular base (m).
    pub const BASE_RADIUS: f64 = 0.20;
    /// Body: depth (x), width (y), height (m).
    pub const DEPTH: f64 = 0.26;
    pub const WIDTH: f64 = 0.32;
    pub const HEIGHT: f64 = 0.30;
    /// Door width from the hinge to the free edge (m).
    pub const DOOR: f64 = 0.31;
    /// Handle: distance from the hinge along the door, protrusion in front of it, height (m).
    pub const HANDLE_ALONG: f64 = 0.27;
    pub const HANDLE_OUT: f64 = 0.035;
    pub const HANDLE_Z: f64 = 0.20;
}

use geometry::*;

/// Kinetic over static friction of the cabinet's base on the desk.
const KINETIC_RATIO: f64 = 0.6;
/// The cabinet's mass (kg) and moment of inertia about its vertical axis (kg·m²): a
/// 26 × 32 × 30 cm MDF carcass on its round base, I = m (a² + b²) / 12. With the friction limit
/// `f_max` of 10–22 N the desk's static friction coefficient is 0.25–0.56 (wood or MDF on a
/// laminate or wooden desk).
const BASE_MASS: f64 = 4.0;
const BASE_INERTIA: f64 = 0.057;
/// Gripper–handle coupling stiffness (N/m): the arm's Cartesian impedance.
pub const GRIP_STIFFNESS: f64 = 1000.0;
/// Its damping (N·s/m): franka_ros's Cartesian impedance controller uses 2√K.
const GRIP_DAMPING: f64 = 63.0;
/// Door inertia about the hinge (kg·m²) and viscous damping (N·m·s/rad).
const DOOR_INERTIA: f64 = 0.06;
const DOOR_DAMPING: f64 = 0.3;
/// Stop below the latched position (rad) and its stiffness (N·m/rad).
const STOP_SLACK: f64 = 0.004;
const STOP_STIFFNESS: f64 = 3000.0;
/// Door travel (rad, 1.5 mm at the handle) over which the latch's bolt rides up its strike
/// before it snaps in.
const BOLT_TRAVEL: f64 = 0.0015 / HANDLE_ALONG;
/// The softest seal: its torque at the latch (N·m, 1 N at the handle).
const MIN_SEAL: f64 = 1.0 * HANDLE_ALONG;
/// The most a gasket squeezes before it goes stiff (rad, 8 mm at the handle).
const MAX_KNEE: f64 = 0.008 / HANDLE_ALONG;

/// Door angle (rad) whose handle is at `p` (the closest point of the arc), in the cabinet frame
/// given by its base centre and yaw. Used by controllers with their own estimate of the pose.
pub fn angle_of_handle(base: [f64; 2], yaw: f64, p: Vector3<f64>) -> f64 {
    let hinge = hinge_world(base, yaw);
    let local = rot2(-yaw) * (Vector2::new(p.x, p.y) - hinge);
    // Handle at R_h·d(θ) + out·n(θ) with d = (−sin θ, −cos θ), n = (−cos θ, sin θ).
    let (a, b) = (HANDLE_ALONG, HANDLE_OUT);
    let phi0 = b.atan2(a);
    // The handle point in local coordinates is ρ·(−sin(θ+φ0), −cos(θ+φ0)).
    (-local.x).atan2(-local.y) - phi0
}

/// World position of the handle for a door angle, cabinet pose `base`, `yaw`.
pub fn handle_world(base: [f64; 2], yaw: f64, theta: f64) -> Vector3<f64> {
    let h = hinge_world(base, yaw);
    let d = Vector2::new(-theta.sin(), -theta.cos());
    let n = Vector2::new(-theta.cos(), theta.sin());
    let p = h + rot2(yaw) * (d * HANDLE_ALONG + n * HANDLE_OUT);
    Vector3::new(p.x, p.y, HANDLE_Z)
}

/// World position of the hinge axis.
pub fn hinge_world(base: [f64; 2], yaw: f64) -> Vector2<f64> {
    Vector2::new(base[0], base[1]) + rot2(yaw) * Vector2::new(-DEPTH / 2.0, WIDTH / 2.0)
}

/// The gripper pose holding the handle at door angle `theta` (fingers along the door normal).
pub fn grip_pose(base: [f64; 2], yaw: f64, theta: f64, closure: f64) -> Pose {
    let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw - theta) * tool_down();
    Pose::new(handle_world(base, yaw, theta), r, closure)
}

fn rot2(a: f64) -> nalgebra::Rotation2<f64> {
    nalgebra::Rotation2::new(a)
}

fn cross2(a: Vector2<f64>, b: Vector2<f64>) -> f64 {
    a.x * b.y - a.y * b.x
}

/// What the cabinet expert may know.
#[derive(Debug, Clone, Copy)]
pub struct CabinetState {
    /// Door angle (rad, 0 latched, > 0 open) and rate.
    pub theta: f64,
    pub theta_dot: f64,
    pub latched: bool,
    /// The handle is in the gripper.
    pub grasped: bool,
    /// Base centre (m) and yaw (rad) now.
    pub base: [f64; 2],
    pub yaw: f64,
    /// Angle where the door meets its seal (rad).
    pub seal_angle: f64,
    /// Force of the gripper on the handle (N, base frame xy).
    pub grip_force: [f64; 2],
}

/// The outcome of a cabinet episode (SI inside; the score uses cm and degrees).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CabinetOutcome {
    /// Remaining opening at the door's free edge (m).
    pub d_slide_m: f64,
    /// Translation of the base centre (m).
    pub d_disp_m: f64,
    /// Rotation of the base (rad).
    pub theta_rot_rad: f64,
    pub latched: bool,
    /// The widest the door was opened during the episode (rad): a door that was never opened
    /// and is still latched has not done the task.
    pub max_opening_rad: f64,
    /// S = 0.3·d_slide[cm] + 0.3·d_disp[cm] + 0.4·θ_rot[deg].
    pub score: f64,
}

impl CabinetOutcome {
    pub(crate) fn new(
        d_slide_m: f64,
        d_disp_m: f64,
        theta_rot_rad: f64,
        latched: bool,
        max_opening_rad: f64,
    ) -> Self {
        let score = 0.3 * d_slide_m * 100.0
            + 0.3 * d_disp_m * 100.0
            + 0.4 * theta_rot_rad.abs().to_degrees();
        Self {
            d_slide_m,
            d_disp_m,
            theta_rot_rad,
            latched,
            max_opening_rad,
            score,
        }
    }
}

/// Hidden per-episode parameters.
#[derive(Debug, Clone, Copy)]
struct Params {
    /// Where the seal starts to resist (rad).
    seal_angle: f64,
    /// The seal is a gasket: soft (N·m/rad) until it is squeezed by `seal_knee` (rad), then
    /// stiff (N·m/rad) as it goes flat. A pushed door stalls at the knee; the latch catches a
    /// cabinet-specific push further into the stiff part.
    seal_soft: f64,
    seal_knee: f64,
    seal_stiff: f64,
    /// How far past flush (rad) the door must be pushed before the latch catches (the strike
    /// plate's position); once latched the door rests flush at 0.
    latch_depth: f64,
    /// The bolt's most resistance (N·m) just before it snaps into the strike: a small, brief
    /// bump on top of the seal's torque.
    bolt_torque: f64,
    /// Hinge friction (N·m).
    friction: f64,
    /// Pull needed to release the latch (N·m at the hinge).
    unlatch_torque: f64,
    /// Angle an unlatched door drifts open to (rad; the cabinet stands slightly tilted) and the
    /// torque that drives it there (N·m, a little above the hinge friction).
    rest_angle: f64,
    rest_torque: f64,
    /// Base: friction force limit (N) and torque limit (N·m).
    f_max: f64,
    tau_max: f64,
}

impl Params {
    /// The seal's torque (N·m) squeezed by `squeeze` (rad).
    fn seal(&self, squeeze: f64) -> f64 {
        let soft = squeeze.clamp(0.0, self.seal_knee);
        let stiff = (squeeze - self.seal_knee).max(0.0);
        self.seal_soft * soft + self.seal_stiff * stiff
    }
}

/// The simulated cabinet.
pub struct Cabinet {
    p: Params,
    base: Vector2<f64>,
    yaw: f64,
    base0: Vector2<f64>,
    yaw0: f64,
    theta: f64,
    theta_dot: f64,
    max_theta: f64,
    latched: bool,
    grasped: bool,
    seal_touching: bool,
    force: Vector2<f64>,
    /// The handle's position at the last tick (for its velocity).
    handle_was: Vector2<f64>,
    /// The base's velocity (m/s) and yaw rate (rad/s).
    base_vel: Vector2<f64>,
    base_spin: f64,
    start: Pose,
    sound: CabinetSound,
}

impl Cabinet {
    /// A new episode: the door latched, the gripper closed on its handle.
    pub fn new(seed: u64) -> Self {
        let mut rng = SimRng::fork(seed, 20);
        let base = Vector2::new(
            BASE_NOMINAL[0] + rng.range(-PLACE_JITTER, PLACE_JITTER),
            BASE_NOMINAL[1] + rng.range(-PLACE_JITTER, PLACE_JITTER),
        );
        let yaw = rng.range(-YAW_JITTER, YAW_JITTER);
        // The base's friction limit, and the push at the handle that latches the door (seal,
        // bolt, hinge friction and the door's drift together) a random fraction of it: closing
        // always can latch without moving the cabinet (the base slips under a push at the
        // handle of about 0.77 f_max), but no fixed push suits all.
        let f_max = rng.range(10.0, 22.0);
        let latch_force = rng.range(0.25, 0.55) * f_max;
        // How much of the seal's torque at the latch lies beyond its knee (at most; a gasket
        // goes stiff within MAX_KNEE): the push past the stall that latching takes.
        let past_knee = rng.range(0.0, 1.0);
        let latch_share = rng.range(0.0, 0.4);
        let friction = rng.range(0.1, 0.3);
        let unlatch_torque = rng.range(0.6, 1.2);
        let rest_angle = rng.range(3.0, 7.0).to_radians();
        let rest_torque = 1.5 * friction + 0.1;
        let bolt_torque = rng.range(0.5, 1.5) * HANDLE_ALONG;
        // Stiffnesses at the handle as fractions of the arm's: the door keeps up with the arm
        // through the soft part and stalls in the stiff one.
        let at_handle = GRIP_STIFFNESS * HANDLE_ALONG * HANDLE_ALONG;
        let seal_soft = rng.range(0.3, 0.8) * at_handle;
        let seal_stiff = rng.range(3.0, 6.0) * at_handle;
        let at_latch =
            (latch_force * HANDLE_ALONG - bolt_torque - rest_torque - friction).max(MIN_SEAL);
        let seal_knee = (at_latch * (1.0 - past_knee) / seal_soft).min(MAX_KNEE);
        let squeeze_at_latch = seal_knee + (at_latch - seal_soft * seal_knee) / seal_stiff;
        // The seal meets the door before it is flush; the strike sits past flush.
        let latch_depth = latch_share * squeeze_at_latch;
        let p = Params {
            seal_angle: squeeze_at_latch - latch_depth,
            seal_soft,
            seal_knee,
            seal_stiff,
            latch_depth,
            bolt_torque,
            friction,
            unlatch_torque,
            rest_angle,
            rest_torque,
            f_max,
            tau_max: f_max * (2.0 / 3.0) * BASE_RADIUS,
        };
        let start = grip_pose([base.x, base.y], yaw, 0.0, 1.0);
        Self {
            p,
            base,
            yaw,
            base0: base,
            yaw0: yaw,
            theta: 0.0,
            theta_dot: 0.0,
            max_theta: 0.0,
            latched: true,
            grasped: true,
            seal_touching: true,
            force: Vector2::zeros(),
            handle_was: Vector2::new(start.position.x, start.position.y),
            base_vel: Vector2::zeros(),
            base_spin: 0.0,
            start,
            sound: CabinetSound::new(SimRng::fork(seed, 21)),
        }
    }

    fn base_arr(&self) -> [f64; 2] {
        [self.base.x, self.base.y]
    }

    /// Torques on the door other than the gripper's (seal, bolt, rest spring, stop), N·m.
    fn door_torques(&self) -> f64 {
        let p = &self.p;
        let mut tau = 0.0;
        tau += p.seal(p.seal_angle - self.theta);
        let to_catch = self.theta + p.latch_depth;
        if !self.latched && to_catch > 0.0 && to_catch < BOLT_TRAVEL {
            tau += p.bolt_torque * (1.0 - to_catch / BOLT_TRAVEL);
        }
        if !self.latched && self.theta < p.rest_angle {
            tau += p.rest_torque;
        }
        let stop = -self.p.latch_depth - STOP_SLACK;
        if self.theta < stop {
            tau += STOP_STIFFNESS * (stop - self.theta) - 5.0 * self.theta_dot.min(0.0);
        }
        tau
    }

    fn step_door(&mut self, tau_grip: f64, dt: f64) {
        if self.latched {
            // The latch holds the door closed until the pull exceeds its release torque.
            if tau_grip > self.p.unlatch_torque {
                self.latched = false;
                self.sound.unlatch();
            } else {
                let hold = -2000.0 * self.theta.max(0.0) - 20.0 * self.theta_dot;
                self.theta_dot += (tau_grip + self.door_torques() + hold) / DOOR_INERTIA * dt;
                self.theta += self.theta_dot * dt;
                return;
            }
        }
        let applied = tau_grip + self.door_torques() - DOOR_DAMPING * self.theta_dot;
        let moving = self.theta_dot.abs() > 1e-3;
        let tau = if !moving && applied.abs() <= self.p.friction {
            self.theta_dot = 0.0;
            0.0
        } else {
            let dir = if moving {
                self.theta_dot.signum()
            } else {
                applied.signum()
            };
            applied - self.p.friction * dir
        };
        let before = self.theta;
        self.theta_dot += tau / DOOR_INERTIA * dt;
        self.theta += self.theta_dot * dt;
        self.events(before);
    }

    /// Seal contact and latching as the door closes.
    fn events(&mut self, before: f64) {
        let speed = -self.theta_dot * HANDLE_ALONG;
        if before >= self.p.seal_angle && self.theta < self.p.seal_angle && !self.seal_touching {
            self.sound.thud(speed);
        }
        self.seal_touching = self.theta < self.p.seal_angle;
        if before > -self.p.latch_depth && self.theta <= -self.p.latch_depth {
            self.latched = true;
            self.sound.click(speed);
        }
    }

    /// Moves the base, a rigid body on Coulomb friction whose limit surface is the ellipse of a
    /// uniformly loaded disc: static until the gripper's push crosses it, then sliding against
    /// kinetic friction opposite its twist (maximum dissipation) until friction stops it.
    fn step_base(&mut self, force: Vector2<f64>, at: Vector2<f64>, dt: f64) {
        let tau = cross2(at - self.base, force);
        let (f_s, t_s) = (self.p.f_max, self.p.tau_max);
        let resting = self.base_vel == Vector2::zeros() && self.base_spin == 0.0;
        if resting && (force.norm() / f_s).hypot(tau / t_s) <= 1.0 {
            return;
        }
        let (f_k, t_k) = (KINETIC_RATIO * f_s, KINETIC_RATIO * t_s);
        let (f_fr, t_fr) = if resting {
            // Breaking away: friction opposes the push that broke it.
            let s = (force.norm() / f_k).hypot(tau / t_k);
            (-force / s, -tau / s)
        } else {
            let n = (f_k * self.base_vel.norm()).hypot(t_k * self.base_spin);
            (
                -self.base_vel * (f_k * f_k / n),
                -self.base_spin * (t_k * t_k / n),
            )
        };
        let vel = self.base_vel + (force + f_fr) * (dt / BASE_MASS);
        let spin = self.base_spin + (tau + t_fr) * (dt / BASE_INERTIA);
        let r2 = BASE_RADIUS * BASE_RADIUS;
        if !resting && vel.dot(&self.base_vel) + spin * self.base_spin * r2 <= 0.0 {
            // Friction stops the base; it cannot push it back.
            self.base_vel = Vector2::zeros();
            self.base_spin = 0.0;
            return;
        }
        self.base_vel = vel;
        self.base_spin = spin;
        self.base += vel * dt;
        self.yaw += spin * dt;
    }

    /// Sliding speed of the base's rim (m/s), for its scrape.
    fn base_speed(&self) -> f64 {
        self.base_vel.norm() + self.base_spin.abs() * BASE_RADIUS
    }
}

impl Task for Cabinet {
    fn kind(&self) -> TaskKind {
        TaskKind::Cabinet
    }

    fn start_pose(&self) -> Pose {
        self.start
    }

    fn workspace(&self) -> WorkspaceBox {
        // The closed door (x ≈ 0.51 at the handle) is outside: the camera sees the door only
        // once it has swung out towards the robot.
        WorkspaceBox {
            min: [0.16, -0.26, -0.01],
            max: [0.47, 0.24, 0.45],
        }
    }

    fn tick(&mut self, robot: &mut Robot, dt: f64) {
        if self.grasped && robot.pose().closure < 0.5 {
            self.grasped = false;
            robot.hold(None);
        }
        let handle = handle_world(self.base_arr(), self.yaw, self.theta);
        let h2 = Vector2::new(handle.x, handle.y);
        let handle_vel = (h2 - self.handle_was) / dt;
        self.handle_was = h2;
        self.force = if self.grasped {
            let (r, v) = (robot.reference_position(), robot.velocity());
            (Vector2::new(r.x, r.y) - h2) * GRIP_STIFFNESS
                + (Vector2::new(v.x, v.y) - handle_vel) * GRIP_DAMPING
        } else {
            Vector2::zeros()
        };
        let hinge = hinge_world(self.base_arr(), self.yaw);
        // θ opens clockwise seen from above (towards the robot), so the opening torque is the
        // negative z moment.
        let tau_grip = -cross2(h2 - hinge, self.force);
        self.step_door(tau_grip, dt);
        self.max_theta = self.max_theta.max(self.theta);
        self.step_base(self.force, h2, dt);
        if self.grasped {
            robot.hold(Some(handle_world(self.base_arr(), self.yaw, self.theta)));
        }
    }

    fn sound(&mut self, robot: &Robot, out: &mut [f32]) {
        let creak = (self.theta_dot.abs() * self.p.friction) as f32;
        let _ = robot;
        self.sound.render(creak, self.base_speed() as f32, out);
    }

    fn scene(&self, robot: &Robot, shapes: &mut Vec<Shape>) {
        shapes.push(Shape::Table { z: 0.0 });
        let yq = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw);
        let b3 = Vector3::new(self.base.x, self.base.y, 0.0);
        shapes.push(Shape::Solid {
            base: b3,
            axis: Vector3::z(),
            r0: BASE_RADIUS,
            r1: BASE_RADIUS,
            height: 0.02,
        });
        shapes.push(Shape::Box {
            center: b3 + Vector3::new(0.0, 0.0, 0.02 + HEIGHT / 2.0),
            half: Vector3::new(DEPTH / 2.0 - 0.01, WIDTH / 2.0, HEIGHT / 2.0),
            rotation: yq,
        });
        let hinge = hinge_world(self.base_arr(), self.yaw);
        let door_rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw - self.theta);
        let mid = hinge
            + rot2(self.yaw) * Vector2::new(-self.theta.sin(), -self.theta.cos()) * (DOOR / 2.0);
        let door_c = Vector3::new(mid.x, mid.y, 0.02 + HEIGHT / 2.0)
            + door_rot * Vector3::new(-0.009, 0.0, 0.0);
        shapes.push(Shape::Box {
            center: door_c,
            half: Vector3::new(0.009, DOOR / 2.0, HEIGHT / 2.0),
            rotation: door_rot,
        });
        let h = handle_world(self.base_arr(), self.yaw, self.theta);
        shapes.push(Shape::Box {
            center: h,
            half: Vector3::new(0.012, 0.012, 0.05),
            rotation: door_rot,
        });
        // The gripper: fingers and hand above the end effector.
        let pose = robot.pose();
        shapes.push(Shape::Box {
            center: pose.position + Vector3::new(0.0, 0.0, 0.07),
            half: Vector3::new(0.03, 0.10, 0.04),
            rotation: UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw - self.theta),
        });
    }

    fn privileged(&self) -> Privileged {
        Privileged::Cabinet(CabinetState {
            theta: self.theta,
            theta_dot: self.theta_dot,
            latched: self.latched,
            grasped: self.grasped,
            base: self.base_arr(),
            yaw: self.yaw,
            seal_angle: self.p.seal_angle,
            grip_force: [self.force.x, self.force.y],
        })
    }

    fn outcome(&self) -> Outcome {
        let d_slide = DOOR * self.theta.max(0.0);
        let d_disp = (self.base - self.base0).norm();
        let rot = wrap(self.yaw - self.yaw0);
        Outcome::Cabinet(CabinetOutcome::new(
            d_slide,
            d_disp,
            rot,
            self.latched,
            self.max_theta,
        ))
    }

    fn trace_value(&self) -> f64 {
        tracing::trace!(
            theta = self.theta.to_degrees(),
            latched = self.latched,
            grasped = self.grasped,
            fx = self.force.x,
            fy = self.force.y,
            bx = self.base.x,
            by = self.base.y,
            yaw = self.yaw.to_degrees(),
            "cabinet"
        );
        self.theta
    }
}

fn wrap(a: f64) -> f64 {
    (a + PI).rem_euclid(2.0 * PI) - PI
}

/// The cabinet's sounds: hinge creak, base scrape, the latch's click, the seal's thud.
struct CabinetSound {
    creak_phase: f32,
    creak_mode: Mode,
    scrape: Biquad,
    scrape_env: OnePole,
    click_hi: Mode,
    click_mid: Mode,
    click_noise: Bursts,
    thud: Mode,
    thud_noise: Bursts,
    room: Room,
    rng: SimRng,
}

impl CabinetSound {
    fn new(mut rng: SimRng) -> Self {
        let room_level = rng.range(0.002, 0.004) as f32;
        Self {
            creak_phase: 0.0,
            creak_mode: Mode::new(rng.range(500.0, 900.0) as f32, 0.03),
            scrape: Biquad::bandpass(900.0, 0.8),
            scrape_env: OnePole::new(20.0),
            click_hi: Mode::new(rng.range(4200.0, 5200.0) as f32, 0.015),
            click_mid: Mode::new(rng.range(2600.0, 3200.0) as f32, 0.025),
            click_noise: Bursts::new(SimRng::new(rng.next_u64())),
            thud: Mode::new(rng.range(110.0, 160.0) as f32, 0.08),
            thud_noise: Bursts::new(SimRng::new(rng.next_u64())),
            room: Room::new(room_level, SimRng::new(rng.next_u64())),
            rng,
        }
    }

    fn click(&mut self, speed: f64) {
        let a = (0.35 + 0.5 * (speed / 0.05).min(1.0)) as f32;
        self.click_hi.strike(a);
        self.click_mid.strike(0.7 * a);
        self.click_noise.trigger(0.6 * a, 5000.0, 0.7, 0.002);
    }

    fn unlatch(&mut self) {
        self.click_mid.strike(0.15);
        self.click_noise.trigger(0.1, 3000.0, 0.7, 0.002);
    }

    fn thud(&mut self, speed: f64) {
        let a = (0.05 + 0.5 * (speed / 0.1).min(1.0)) as f32;
        self.thud.strike(a);
        self.thud_noise.trigger(0.4 * a, 350.0, 0.8, 0.01);
    }

    fn render(&mut self, creak: f32, base_speed: f32, out: &mut [f32]) {
        // Stick-slip: a pulse train whose rate follows the hinge's speed.
        let rate = 40.0 + 1500.0 * creak;
        for s in out.iter_mut() {
            let mut x = 0.0;
            if creak > 1e-4 {
                self.creak_phase += rate / crate::sim::acoustics::SAMPLE_RATE;
                if self.creak_phase >= 1.0 {
                    self.creak_phase -= 1.0;
                    self.creak_mode
                        .strike((0.6 * creak).min(0.08) * (0.7 + 0.3 * self.rng.white()));
                }
            }
            x += self.creak_mode.sample();
            let env = self.scrape_env.process((base_speed * 4.0).min(0.3));
            x += env * self.scrape.process(self.rng.white());
            x += self.click_hi.sample() + self.click_mid.sample() + self.click_noise.sample();
            x += self.thud.sample() + self.thud_noise.sample();
            *s = x + self.room.sample();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn handle_angle_round_trip() {
        for theta in [0.0, 0.3, 1.2] {
            let p = handle_world([0.6, 0.0], 0.03, theta);
            assert!((angle_of_handle([0.6, 0.0], 0.03, p) - theta).abs() < 1e-9);
        }
    }

    /// Holds the arm's impedance target `depth` (m) inside the latched door's handle for
    /// `seconds`: the cabinet, its base's translation (m) and rotation (rad), and how far the
    /// handle went (m).
    fn over_push(seed: u64, depth: f64, seconds: f64) -> (Cabinet, f64, f64, f64) {
        let mut cab = Cabinet::new(seed);
        let start = cab.start_pose();
        let mut robot = Robot::new(start, SimRng::new(seed));
        let inward = rot2(cab.yaw) * Vector2::new(1.0, 0.0);
        robot.set_target(Pose {
            position: start.position + Vector3::new(inward.x, inward.y, 0.0) * depth,
            ..start
        });
        let dt = 1e-3;
        for _ in 0..(seconds / dt).round() as usize {
            robot.tick(dt);
            cab.tick(&mut robot, dt);
        }
        let Outcome::Cabinet(o) = cab.outcome() else {
            unreachable!()
        };
        let handle = handle_world(cab.base_arr(), cab.yaw, cab.theta);
        let travel = (handle - start.position).norm();
        (cab, o.d_disp_m, o.theta_rot_rad, travel)
    }

    #[test]
    fn an_over_push_slides_the_cabinet_as_far_as_the_arm_pushes_it() {
        // The arm's target 5 cm inside a latched door: 50 N through its impedance. Sliding
        // stops once the arm's spring has relaxed to the base's kinetic friction for that push
        // (the limit surface's force for its lever arm), so the handle ends that force / K
        // short of the target — as a 4 kg cabinet on a desk would, after one damped swing.
        let depth = 0.05;
        for seed in 0..6 {
            let (cab, d_disp, rot, travel) = over_push(seed, depth, 1.0);
            let inward = rot2(cab.yaw0) * Vector2::new(1.0, 0.0);
            let h = handle_world([cab.base0.x, cab.base0.y], cab.yaw0, 0.0);
            let lever = cross2(Vector2::new(h.x, h.y) - cab.base0, inward);
            let p = cab.p;
            let slip = p.f_max / (1.0 + (lever * p.f_max / p.tau_max).powi(2)).sqrt();
            let expected = depth - KINETIC_RATIO * slip / GRIP_STIFFNESS;
            assert!(
                (travel - expected).abs() < 0.003,
                "seed {seed}: the handle went {:.1} cm, not {:.1} cm",
                100.0 * travel,
                100.0 * expected
            );
            // Split by the limit surface into a slide of about 3 cm and a turn of about 5°:
            // S ≈ 3 for one over-push of 5 cm.
            assert!(
                d_disp > 0.025 && rot.abs() > 4f64.to_radians(),
                "seed {seed}"
            );
            assert!(cab.latched);
            // A 4 kg body under tens of newtons, not a creep: most of the slide within 0.2 s.
            let (_, early, _, _) = over_push(seed, depth, 0.2);
            assert!(
                early > 0.5 * d_disp,
                "seed {seed}: {early} of {d_disp} m in 0.2 s"
            );
        }
    }

    #[test]
    fn the_door_stalls_on_its_seal_a_cabinet_specific_push_before_it_latches() {
        let r = HANDLE_ALONG;
        let arm = GRIP_STIFFNESS * r * r;
        let mut past_stall = Vec::new();
        for seed in 0..200 {
            let p = Cabinet::new(seed).p;
            // The door keeps up with the arm through the soft part, stalls in the stiff one.
            assert!(p.seal_soft < arm && p.seal_stiff > 2.3 * arm);
            // What the push must beat at the knee and at the catch (N at the handle).
            let drift = p.rest_torque + p.friction;
            let knee = (drift + p.seal(p.seal_knee)) / r;
            let catch = (drift + p.seal(p.seal_angle + p.latch_depth) + p.bolt_torque) / r;
            past_stall.push(catch - knee);
            // Latching never takes the push that slides the base (about 0.77 f_max).
            assert!(
                catch < 0.6 * p.f_max,
                "seed {seed}: {catch} N of {} N",
                p.f_max
            );
        }
        past_stall.sort_by(f64::total_cmp);
        // Some latch just past the stall (the bolt alone), others only 5 N and more past it.
        assert!(
            past_stall[10] < 1.5 && past_stall[190] > 5.0,
            "{past_stall:?}"
        );
    }

    #[test]
    fn score_units() {
        let o = CabinetOutcome::new(0.01, 0.02, 1f64.to_radians(), false, 1.0);
        assert!((o.score - (0.3 + 0.6 + 0.4)).abs() < 1e-9);
    }
}
