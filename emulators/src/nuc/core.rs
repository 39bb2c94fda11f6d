//! The NUC's protocol state machine without sockets or clocks: commands in, states out.
//! The Python bridge (`nuc/avp_nuc_bridge.py`) implements the same rules; keep them in step.
//!
//! - Commands arrive here authenticated and in order: the socket layer ([`super`]) checks the
//!   MAC, the handshake and the strictly increasing command numbers.
//! - `Idle` until a session opens ([`NucCore::open_session`]), then `Holding` the pose the arm
//!   is at.
//! - A valid setpoint close enough to the held pose ([`RESUME_MAX_DISTANCE_M`],
//!   [`RESUME_MAX_ANGLE_RAD`]) starts `Tracking`; a far one is refused, so a host whose plan
//!   drifted while the link was down cannot yank the arm.
//! - While tracking, no setpoint for the watchdog period → `Holding` the last commanded pose
//!   with zero velocity, flag [`ErrorFlags::WATCHDOG`].
//! - Second line of defence: a setpoint outside the workspace box, or (while tracking) whose
//!   step from the last applied one exceeds the Panda's Cartesian velocity or acceleration
//!   limits for its time step, is refused and held on, with its [`Refusal`] in the state.
//! - A fault from the arm → `Error` until `Recover`.

use avp_protocol::nuc_link::{
    ErrorFlags, HostToNuc, Refusal, RobotMode, RobotState, Setpoint, DEFAULT_WORKSPACE_MAX,
    DEFAULT_WORKSPACE_MIN, PANDA_MAX_ANGULAR_ACCELERATION, PANDA_MAX_ANGULAR_VELOCITY,
    PANDA_MAX_LINEAR_ACCELERATION, PANDA_MAX_LINEAR_VELOCITY, RESUME_MAX_ANGLE_RAD,
    RESUME_MAX_DISTANCE_M, STEP_MIN_DT_S,
};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use super::model::{CommandedPose, ModelState, RobotModel};

/// Counters of the emulated NUC.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NucStats {
    /// States produced (sent or dropped by fault injection).
    pub states: u64,
    /// States dropped by fault injection.
    pub states_dropped: u64,
    /// States sent out of order by fault injection.
    pub states_reordered: u64,
    /// Setpoints applied.
    pub setpoints_applied: u64,
    /// Commands dropped as not newer than one already applied in the session (old, repeated
    /// or replayed numbers).
    pub commands_stale: u64,
    /// Setpoints refused (any [`Refusal`]).
    pub setpoints_rejected: u64,
    /// Of those: outside the workspace box.
    pub refused_workspace: u64,
    /// Of those: a step beyond the velocity limits.
    pub refused_velocity: u64,
    /// Of those: a step beyond the acceleration limits.
    pub refused_acceleration: u64,
    /// Times the watchdog switched to holding.
    pub watchdog_holds: u64,
    /// NUC time from the last applied setpoint to the latest watchdog hold, µs: the watchdog
    /// period plus the tick's lateness.
    pub watchdog_hold_after_us: u64,
    /// Datagrams that did not decode (COBS, length, CRC, message).
    pub decode_errors: u64,
    /// Datagrams of another link version (e.g. the unauthenticated v1).
    pub wrong_version: u64,
    /// Datagrams whose MAC did not verify (no key, another key, another session).
    pub bad_mac: u64,
    /// Commands with no session to verify them against.
    pub no_session: u64,
    /// Authenticated commands from another address than the session's (a captured datagram
    /// replayed by someone else).
    pub wrong_peer: u64,
    /// The running session's hello from another address than the session's (a captured hello
    /// replayed to hijack the session): refused unanswered.
    pub hello_replays: u64,
    /// Hellos answered (offers; a replayed hello is answered too, and opens nothing).
    pub hellos_answered: u64,
    /// Sessions opened (a command under an offer's session key).
    pub sessions_opened: u64,
    /// Ticks that left datagrams in the socket because the per-tick bound was reached.
    pub ticks_at_drain_limit: u64,
    /// Datagrams read from the socket.
    pub datagrams: u64,
}

impl NucStats {
    /// Every datagram dropped before it reached the state machine.
    pub fn refused_datagrams(&self) -> u64 {
        self.decode_errors
            + self.wrong_version
            + self.bad_mac
            + self.no_session
            + self.commands_stale
            + self.wrong_peer
            + self.hello_replays
    }
}

/// The NUC's own workspace box (m, base frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NucWorkspace {
    /// Lower corner.
    pub min: Vector3<f64>,
    /// Upper corner.
    pub max: Vector3<f64>,
}

impl Default for NucWorkspace {
    /// [`DEFAULT_WORKSPACE_MIN`] … [`DEFAULT_WORKSPACE_MAX`]: the Panda's reach.
    fn default() -> Self {
        let v = |a: [f32; 3]| Vector3::from(a.map(f64::from));
        Self {
            min: v(DEFAULT_WORKSPACE_MIN),
            max: v(DEFAULT_WORKSPACE_MAX),
        }
    }
}

impl NucWorkspace {
    fn contains(&self, p: &Vector3<f64>) -> bool {
        (0..3).all(|i| self.min[i] <= p[i] && p[i] <= self.max[i])
    }
}

/// The last applied setpoint while tracking, for the step check.
#[derive(Debug, Clone, Copy)]
struct Reference {
    pose: CommandedPose,
    t_host_us: u64,
    /// Velocity of the step that led here (linear m/s, rotation rate rad/s) and that step's
    /// duration (s), once known.
    velocity: Option<(Vector3<f64>, f64, f64)>,
}

/// What the socket layer must do after a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SessionEvent {
    /// Nothing.
    None,
    /// A hello: answer it and stream states to its sender.
    Hello {
        /// The hello's `t_host_us`, to echo.
        t_host_us: u64,
    },
    /// Bye: stop streaming.
    Bye,
}

/// The state machine around a [`RobotModel`].
pub struct NucCore<M> {
    model: M,
    mode: RobotMode,
    held: CommandedPose,
    reference: Option<Reference>,
    workspace: NucWorkspace,
    refusal: Refusal,
    refused_setpoints: u32,
    last_command: (u32, u64),
    last_setpoint_at: f64,
    flags: ErrorFlags,
    state_seq: u32,
    watchdog_s: f64,
    stats: NucStats,
}

impl<M: RobotModel> NucCore<M> {
    /// Idle, around `model`, with a watchdog of `watchdog_s` seconds.
    pub fn new(model: M, watchdog_s: f64) -> Self {
        let held = measured_command(&model.state());
        Self {
            model,
            mode: RobotMode::Idle,
            held,
            reference: None,
            workspace: NucWorkspace::default(),
            refusal: Refusal::None,
            refused_setpoints: 0,
            last_command: (0, 0),
            last_setpoint_at: 0.0,
            flags: ErrorFlags::NONE,
            state_seq: 0,
            watchdog_s,
            stats: NucStats::default(),
        }
    }

    /// With the NUC's own workspace box instead of the default.
    pub fn with_workspace(mut self, workspace: NucWorkspace) -> Self {
        self.workspace = workspace;
        self
    }

    /// A session opened: forget the last one's commands and refusals, hold where the arm is.
    pub fn open_session(&mut self) {
        self.last_command = (0, 0);
        self.refusal = Refusal::None;
        self.refused_setpoints = 0;
        if self.mode != RobotMode::Error {
            self.hold_at(measured_command(&self.model.state()));
        }
    }

    /// Applies one authenticated, in-order command received at NUC time `now` (s). Hellos are
    /// the socket layer's; here they do nothing.
    pub fn handle(&mut self, msg: &HostToNuc, now: f64) -> SessionEvent {
        match msg {
            HostToNuc::Hello(h) => {
                return SessionEvent::Hello {
                    t_host_us: h.t_host_us,
                };
            }
            HostToNuc::Bye(h) => {
                self.last_command = (h.seq, h.t_host_us);
                if self.mode != RobotMode::Error {
                    self.hold_at(self.held.still());
                    self.mode = RobotMode::Idle;
                }
                return SessionEvent::Bye;
            }
            HostToNuc::Setpoint(sp) => {
                self.last_command = (sp.seq, sp.t_host_us);
                self.on_setpoint(sp, now);
            }
            HostToNuc::Hold(h) => {
                self.last_command = (h.seq, h.t_host_us);
                if self.mode == RobotMode::Tracking {
                    self.hold_at(self.held.still());
                }
            }
            HostToNuc::Recover(h) => {
                self.last_command = (h.seq, h.t_host_us);
                self.model.recover();
                self.flags = ErrorFlags::NONE;
                self.hold_at(measured_command(&self.model.state()));
            }
        }
        SessionEvent::None
    }

    /// Advances the model by `dt` at NUC time `now` (s) and returns the state to send.
    pub fn tick(&mut self, now: f64, dt: f64) -> RobotState {
        if self.mode == RobotMode::Tracking && now - self.last_setpoint_at > self.watchdog_s {
            self.stats.watchdog_holds += 1;
            self.stats.watchdog_hold_after_us = ((now - self.last_setpoint_at) * 1e6) as u64;
            self.hold_at(self.held.still());
            self.flags |= ErrorFlags::WATCHDOG;
        }
        self.model.step(dt);
        let s = self.model.state();
        if !s.errors.faults().is_empty() && self.mode != RobotMode::Idle {
            self.mode = RobotMode::Error;
        }
        self.stats.states += 1;
        let seq = self.state_seq;
        self.state_seq = self.state_seq.wrapping_add(1);
        let mut state = robot_state(
            seq,
            now,
            self.last_command,
            &s,
            s.errors | self.flags,
            self.mode,
        );
        state.refusal = self.refusal;
        state.refused_setpoints = self.refused_setpoints;
        state.refused_datagrams = self.stats.refused_datagrams().min(u64::from(u32::MAX)) as u32;
        state
    }

    /// The controller mode.
    pub fn mode(&self) -> RobotMode {
        self.mode
    }

    /// Counters (the socket layer adds its own).
    pub fn stats_mut(&mut self) -> &mut NucStats {
        &mut self.stats
    }

    /// Counters so far.
    pub fn stats(&self) -> NucStats {
        self.stats
    }

    /// The model.
    pub fn model_mut(&mut self) -> &mut M {
        &mut self.model
    }

    fn on_setpoint(&mut self, sp: &Setpoint, now: f64) {
        let Some(cmd) = sp.is_valid().then(|| to_command(sp)).flatten() else {
            return self.reject(Refusal::Invalid);
        };
        if !matches!(self.mode, RobotMode::Tracking | RobotMode::Holding) {
            return self.reject(Refusal::NotReady);
        }
        if !self.workspace.contains(&cmd.position) {
            return self.reject(Refusal::Workspace);
        }
        let mut velocity = None;
        let resumed = self.mode == RobotMode::Holding;
        if resumed {
            if !near(&cmd, &self.held) {
                return self.reject(Refusal::ResumeTooFar);
            }
            self.mode = RobotMode::Tracking;
            self.flags = ErrorFlags::NONE;
        } else if let Some(r) = &self.reference {
            match step_check(r, &cmd, sp.t_host_us) {
                Ok(v) => velocity = v,
                Err(why) => return self.reject(why),
            }
        }
        // The reference moves on once at least STEP_MIN_DT_S has passed (or on a resume), so
        // velocities and accelerations are judged over steps of at least 1 ms: finite
        // differences of f32 poses over shorter ones would be noise.
        if resumed || velocity.is_some() || self.reference.is_none() {
            self.reference = Some(Reference {
                pose: cmd,
                t_host_us: sp.t_host_us,
                velocity,
            });
        }
        self.held = cmd;
        self.model.observe_setpoint(sp);
        self.model.command(&cmd);
        self.last_setpoint_at = now;
        self.stats.setpoints_applied += 1;
    }

    /// Refuses a setpoint: flag, reason, counters, and hold the last applied pose.
    fn reject(&mut self, why: Refusal) {
        self.stats.setpoints_rejected += 1;
        match why {
            Refusal::Workspace => self.stats.refused_workspace += 1,
            Refusal::Velocity => self.stats.refused_velocity += 1,
            Refusal::Acceleration => self.stats.refused_acceleration += 1,
            _ => {}
        }
        self.refusal = why;
        self.refused_setpoints = self.refused_setpoints.saturating_add(1);
        self.flags |= ErrorFlags::SETPOINT_REJECTED;
        if self.mode == RobotMode::Tracking {
            self.hold_at(self.held.still());
        }
    }

    fn hold_at(&mut self, pose: CommandedPose) {
        self.held = pose;
        self.model.command(&pose);
        self.mode = RobotMode::Holding;
        self.reference = None;
    }
}

/// The step from the reference `r` to `cmd` against the Panda's Cartesian limits, with `dt`
/// from the host timestamps. Under [`STEP_MIN_DT_S`] only the velocity is checked, as if
/// `dt` were [`STEP_MIN_DT_S`], and `None` is returned (the reference stays); otherwise the
/// step's velocity and duration, for the next acceleration check. The acceleration is the
/// change of velocity between two consecutive steps over the time between their middles.
#[allow(clippy::type_complexity)]
fn step_check(
    r: &Reference,
    cmd: &CommandedPose,
    t_host_us: u64,
) -> Result<Option<(Vector3<f64>, f64, f64)>, Refusal> {
    // In whole µs: f32 0.001 widened to f64 is a hair above 1 ms, and a step of exactly 1 ms
    // must count as one.
    let dt_us = t_host_us.saturating_sub(r.t_host_us);
    let min_us = (f64::from(STEP_MIN_DT_S) * 1e6).round() as u64;
    let dt = dt_us.max(min_us) as f64 * 1e-6;
    let v = (cmd.position - r.pose.position) / dt;
    let w = cmd.orientation.angle_to(&r.pose.orientation) / dt;
    if v.norm() > f64::from(PANDA_MAX_LINEAR_VELOCITY) || w > f64::from(PANDA_MAX_ANGULAR_VELOCITY)
    {
        return Err(Refusal::Velocity);
    }
    if dt_us < min_us {
        return Ok(None);
    }
    if let Some((v0, w0, dt0)) = r.velocity {
        let between = 0.5 * (dt0 + dt);
        if (v - v0).norm() / between > f64::from(PANDA_MAX_LINEAR_ACCELERATION)
            || (w - w0).abs() / between > f64::from(PANDA_MAX_ANGULAR_ACCELERATION)
        {
            return Err(Refusal::Acceleration);
        }
    }
    Ok(Some((v, w, dt)))
}

fn near(a: &CommandedPose, b: &CommandedPose) -> bool {
    (a.position - b.position).norm() <= f64::from(RESUME_MAX_DISTANCE_M)
        && a.orientation.angle_to(&b.orientation) <= f64::from(RESUME_MAX_ANGLE_RAD)
}

fn measured_command(s: &ModelState) -> CommandedPose {
    CommandedPose {
        position: s.position,
        orientation: s.orientation,
        linear_velocity: Vector3::zeros(),
        angular_velocity: Vector3::zeros(),
        gripper: s.gripper,
    }
}

/// A wire setpoint as a command (`None` if its quaternion is degenerate).
pub fn to_command(sp: &Setpoint) -> Option<CommandedPose> {
    let v = |a: [f32; 3]| Vector3::new(f64::from(a[0]), f64::from(a[1]), f64::from(a[2]));
    let [x, y, z, w] = sp.orientation.map(f64::from);
    let q = Quaternion::new(w, x, y, z);
    (q.norm() > 0.5).then(|| CommandedPose {
        position: v(sp.position),
        orientation: UnitQuaternion::from_quaternion(q),
        linear_velocity: v(sp.linear_velocity),
        angular_velocity: v(sp.angular_velocity),
        gripper: f64::from(sp.gripper),
    })
}

fn robot_state(
    seq: u32,
    now: f64,
    last: (u32, u64),
    s: &ModelState,
    errors: ErrorFlags,
    mode: RobotMode,
) -> RobotState {
    let q = s.orientation.quaternion();
    RobotState {
        seq,
        t_nuc_us: (now * 1e6).max(0.0) as u64,
        last_command_seq: last.0,
        last_command_t_host_us: last.1,
        position: s.position.map(|v| v as f32).into(),
        orientation: [q.i as f32, q.j as f32, q.k as f32, q.w as f32],
        joint_positions: s.joint_positions.map(|v| v as f32),
        gripper: s.gripper as f32,
        errors,
        mode,
        refusal: Refusal::None,
        refused_setpoints: 0,
        refused_datagrams: 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nuc::model::FirstOrderRobot;
    use avp_protocol::nuc_link::Hold;

    fn core() -> NucCore<FirstOrderRobot> {
        let model =
            FirstOrderRobot::new(Vector3::new(0.5, 0.0, 0.3), UnitQuaternion::identity(), 0.0);
        NucCore::new(model, 0.05)
    }

    fn setpoint(seq: u32, x: f32) -> HostToNuc {
        HostToNuc::Setpoint(Setpoint {
            seq,
            t_host_us: u64::from(seq) * 1000,
            position: [x, 0.0, 0.3],
            orientation: [0.0, 0.0, 0.0, 1.0],
            linear_velocity: [0.0; 3],
            angular_velocity: [0.0; 3],
            gripper: 0.0,
        })
    }

    #[test]
    fn open_then_near_setpoint_tracks_and_watchdog_holds() {
        let mut c = core();
        assert_eq!(c.mode(), RobotMode::Idle);
        c.open_session();
        assert_eq!(c.mode(), RobotMode::Holding);
        c.handle(&setpoint(1, 0.505), 0.001);
        assert_eq!(c.mode(), RobotMode::Tracking);
        let s = c.tick(0.04, 0.001);
        assert_eq!((s.mode, s.last_command_seq), (RobotMode::Tracking, 1));
        let s = c.tick(0.0515, 0.001);
        assert_eq!(s.mode, RobotMode::Holding);
        assert!(s.errors.contains(ErrorFlags::WATCHDOG));
        assert_eq!(c.stats().watchdog_holds, 1);
    }

    #[test]
    fn far_setpoint_after_hold_is_refused() {
        let mut c = core();
        c.open_session();
        c.handle(&setpoint(5, 0.6), 0.0);
        assert_eq!(c.mode(), RobotMode::Holding);
        let s = c.tick(0.001, 0.001);
        assert!(s.errors.contains(ErrorFlags::SETPOINT_REJECTED));
        assert_eq!((s.refusal, s.refused_setpoints), (Refusal::ResumeTooFar, 1));
        c.handle(&setpoint(6, 0.5), 0.002);
        assert_eq!(c.mode(), RobotMode::Tracking);
        c.handle(
            &HostToNuc::Hold(Hold {
                seq: 7,
                t_host_us: 7,
            }),
            0.004,
        );
        assert_eq!(c.mode(), RobotMode::Holding);
    }

    #[test]
    fn steps_beyond_the_panda_limits_and_the_workspace_are_refused_and_held() {
        let mut c = core();
        c.open_session();
        c.handle(&setpoint(1, 0.5), 0.0);
        c.handle(&setpoint(2, 0.5005), 0.001); // 0.5 m/s
        assert_eq!(c.mode(), RobotMode::Tracking);
        c.handle(&setpoint(3, 0.5035), 0.002); // 3 m/s
        let s = c.tick(0.002, 0.001);
        assert_eq!((s.mode, s.refusal), (RobotMode::Holding, Refusal::Velocity));
        // 0 → 1.5 m/s within 1 ms: 1500 m/s².
        c.handle(&setpoint(4, 0.5005), 0.003);
        c.handle(&setpoint(5, 0.5005), 0.004);
        c.handle(&setpoint(6, 0.502), 0.005);
        let s = c.tick(0.005, 0.001);
        assert_eq!(
            (s.mode, s.refusal),
            (RobotMode::Holding, Refusal::Acceleration)
        );
        let mut c = core().with_workspace(NucWorkspace {
            min: Vector3::new(0.0, -0.5, 0.0),
            max: Vector3::new(0.5005, 0.5, 1.0),
        });
        c.open_session();
        c.handle(&setpoint(1, 0.5004), 0.0);
        c.handle(&setpoint(2, 0.5006), 0.001);
        let s = c.tick(0.001, 0.001);
        assert_eq!(
            (s.mode, s.refusal, s.refused_setpoints),
            (RobotMode::Holding, Refusal::Workspace, 1)
        );
        let st = c.stats();
        assert_eq!((st.refused_workspace, st.setpoints_rejected), (1, 1));
    }

    #[test]
    fn fault_goes_to_error_until_recover() {
        let mut c = core();
        c.open_session();
        c.model_mut().inject_fault(ErrorFlags::REFLEX);
        let s = c.tick(0.001, 0.001);
        assert_eq!(s.mode, RobotMode::Error);
        assert!(s.errors.contains(ErrorFlags::REFLEX));
        c.handle(&setpoint(1, 0.5), 0.002);
        assert_eq!(c.stats().setpoints_rejected, 1);
        c.handle(
            &HostToNuc::Recover(Hold {
                seq: 2,
                t_host_us: 2,
            }),
            0.003,
        );
        let s = c.tick(0.004, 0.001);
        assert_eq!((s.mode, s.errors), (RobotMode::Holding, ErrorFlags::NONE));
    }
}
