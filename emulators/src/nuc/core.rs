//! The NUC's protocol state machine without sockets or clocks: commands in, states out.
//! The Python bridge (`nuc/avp_nuc_bridge.py`) implements the same rules; keep them in step.
//!
//! - Commands (setpoints, holds, recovers) share one sequence; one not newer than the last
//!   applied is dropped (UDP reordering).
//! - `Idle` until a hello, then `Holding` the pose the arm is at.
//! - A valid setpoint close enough to the held pose ([`RESUME_MAX_DISTANCE_M`],
//!   [`RESUME_MAX_ANGLE_RAD`]) starts `Tracking`; a far one is refused, so a host whose plan
//!   drifted while the link was down cannot yank the arm.
//! - While tracking, no setpoint for the watchdog period → `Holding` the last commanded pose
//!   with zero velocity, flag [`ErrorFlags::WATCHDOG`].
//! - A fault from the arm → `Error` until `Recover`.

use avp_protocol::nuc_link::{
    ControllerMode, ErrorFlags, HostToNuc, RobotState, Setpoint, RESUME_MAX_ANGLE_RAD,
    RESUME_MAX_DISTANCE_M,
};
use avp_protocol::{SeqEvent, SeqTracker};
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
    /// Commands dropped as older than one already applied.
    pub commands_stale: u64,
    /// Setpoints refused (invalid, too far to resume, or in error).
    pub setpoints_rejected: u64,
    /// Times the watchdog switched to holding.
    pub watchdog_holds: u64,
    /// Datagrams that did not decode.
    pub decode_errors: u64,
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
    mode: ControllerMode,
    held: CommandedPose,
    commands: SeqTracker,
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
            mode: ControllerMode::Idle,
            held,
            commands: SeqTracker::new(),
            last_command: (0, 0),
            last_setpoint_at: 0.0,
            flags: ErrorFlags::NONE,
            state_seq: 0,
            watchdog_s,
            stats: NucStats::default(),
        }
    }

    /// Applies one command received at NUC time `now` (s).
    pub fn handle(&mut self, msg: &HostToNuc, now: f64) -> SessionEvent {
        match msg {
            HostToNuc::Hello(h) => {
                self.commands.reset();
                if self.mode != ControllerMode::Error {
                    self.hold_at(measured_command(&self.model.state()));
                }
                return SessionEvent::Hello {
                    t_host_us: h.t_host_us,
                };
            }
            HostToNuc::Bye => {
                if self.mode != ControllerMode::Error {
                    self.hold_at(self.held.still());
                    self.mode = ControllerMode::Idle;
                }
                return SessionEvent::Bye;
            }
            HostToNuc::Setpoint(sp) => self.on_setpoint(sp, now),
            HostToNuc::Hold(h) => {
                if self.fresh(h.seq, h.t_host_us) && self.mode == ControllerMode::Tracking {
                    self.hold_at(self.held.still());
                }
            }
            HostToNuc::Recover(h) => {
                if self.fresh(h.seq, h.t_host_us) {
                    self.model.recover();
                    self.flags = ErrorFlags::NONE;
                    self.hold_at(measured_command(&self.model.state()));
                }
            }
        }
        SessionEvent::None
    }

    /// Advances the model by `dt` at NUC time `now` (s) and returns the state to send.
    pub fn tick(&mut self, now: f64, dt: f64) -> RobotState {
        if self.mode == ControllerMode::Tracking && now - self.last_setpoint_at > self.watchdog_s {
            self.stats.watchdog_holds += 1;
            self.hold_at(self.held.still());
            self.flags |= ErrorFlags::WATCHDOG;
        }
        self.model.step(dt);
        let s = self.model.state();
        if !s.errors.faults().is_empty() && self.mode != ControllerMode::Idle {
            self.mode = ControllerMode::Error;
        }
        self.stats.states += 1;
        let seq = self.state_seq;
        self.state_seq = self.state_seq.wrapping_add(1);
        robot_state(
            seq,
            now,
            self.last_command,
            &s,
            s.errors | self.flags,
            self.mode,
        )
    }

    /// The controller mode.
    pub fn mode(&self) -> ControllerMode {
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
        if !self.fresh(sp.seq, sp.t_host_us) {
            return;
        }
        let usable = sp.is_valid()
            && matches!(
                self.mode,
                ControllerMode::Tracking | ControllerMode::Holding
            );
        let Some(cmd) = usable.then(|| to_command(sp)).flatten() else {
            return self.reject();
        };
        if self.mode == ControllerMode::Holding {
            if !near(&cmd, &self.held) {
                return self.reject();
            }
            self.mode = ControllerMode::Tracking;
            self.flags = ErrorFlags::NONE;
        }
        self.held = cmd;
        self.model.observe_setpoint(sp);
        self.model.command(&cmd);
        self.last_setpoint_at = now;
        self.stats.setpoints_applied += 1;
    }

    /// Whether a command is newer than the last applied; records it if so.
    fn fresh(&mut self, seq: u32, t_host_us: u64) -> bool {
        if self.commands.observe(seq) == SeqEvent::Late {
            self.stats.commands_stale += 1;
            return false;
        }
        self.last_command = (seq, t_host_us);
        true
    }

    fn reject(&mut self) {
        self.stats.setpoints_rejected += 1;
        self.flags |= ErrorFlags::SETPOINT_REJECTED;
    }

    fn hold_at(&mut self, pose: CommandedPose) {
        self.held = pose;
        self.model.command(&pose);
        self.mode = ControllerMode::Holding;
    }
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
    mode: ControllerMode,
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
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nuc::model::FirstOrderRobot;
    use avp_protocol::nuc_link::{Hold, HostHello};

    fn core() -> NucCore<FirstOrderRobot> {
        let model =
            FirstOrderRobot::new(Vector3::new(0.5, 0.0, 0.3), UnitQuaternion::identity(), 0.0);
        NucCore::new(model, 0.05)
    }

    fn setpoint(seq: u32, x: f32) -> HostToNuc {
        HostToNuc::Setpoint(Setpoint {
            seq,
            t_host_us: u64::from(seq),
            position: [x, 0.0, 0.3],
            orientation: [0.0, 0.0, 0.0, 1.0],
            linear_velocity: [0.0; 3],
            angular_velocity: [0.0; 3],
            gripper: 0.0,
        })
    }

    fn hello() -> HostToNuc {
        HostToNuc::Hello(HostHello {
            protocol_version: 1,
            t_host_us: 0,
        })
    }

    #[test]
    fn hello_then_near_setpoint_tracks_and_watchdog_holds() {
        let mut c = core();
        assert_eq!(c.mode(), ControllerMode::Idle);
        assert!(matches!(
            c.handle(&hello(), 0.0),
            SessionEvent::Hello { .. }
        ));
        assert_eq!(c.mode(), ControllerMode::Holding);
        c.handle(&setpoint(1, 0.505), 0.001);
        assert_eq!(c.mode(), ControllerMode::Tracking);
        let s = c.tick(0.04, 0.001);
        assert_eq!((s.mode, s.last_command_seq), (ControllerMode::Tracking, 1));
        let s = c.tick(0.0515, 0.001);
        assert_eq!(s.mode, ControllerMode::Holding);
        assert!(s.errors.contains(ErrorFlags::WATCHDOG));
        assert_eq!(c.stats().watchdog_holds, 1);
    }

    #[test]
    fn far_setpoint_after_hold_is_refused_and_stale_commands_dropped() {
        let mut c = core();
        c.handle(&hello(), 0.0);
        c.handle(&setpoint(5, 0.6), 0.0);
        assert_eq!(c.mode(), ControllerMode::Holding);
        assert!(c
            .tick(0.001, 0.001)
            .errors
            .contains(ErrorFlags::SETPOINT_REJECTED));
        c.handle(&setpoint(6, 0.5), 0.002);
        assert_eq!(c.mode(), ControllerMode::Tracking);
        c.handle(&setpoint(4, 0.5), 0.003);
        assert_eq!(c.stats().commands_stale, 1);
        c.handle(
            &HostToNuc::Hold(Hold {
                seq: 7,
                t_host_us: 7,
            }),
            0.004,
        );
        assert_eq!(c.mode(), ControllerMode::Holding);
    }

    #[test]
    fn fault_goes_to_error_until_recover() {
        let mut c = core();
        c.handle(&hello(), 0.0);
        c.model_mut().inject_fault(ErrorFlags::REFLEX);
        let s = c.tick(0.001, 0.001);
        assert_eq!(s.mode, ControllerMode::Error);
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
        assert_eq!(
            (s.mode, s.errors),
            (ControllerMode::Holding, ErrorFlags::NONE)
        );
    }
}
