//! Messages between the host and the NUC (the real-time PC that drives the Franka Panda), over
//! UDP.
//!
//! One datagram carries exactly one authenticated frame (feature `auth`, [`auth`]):
//! `COBS(version ‖ postcard ‖ HMAC-SHA256 tag (16 bytes) ‖ CRC-32C) ‖ 0x00`, version
//! [`NUC_LINK_VERSION`]. Host and NUC share a pre-shared key; a [`HostToNuc::Hello`] /
//! [`NucToHost::Hello`] handshake, authenticated with a key derived from it, agrees a nonce from
//! each side, and every other datagram is authenticated with a session key derived from the key
//! and both nonces, so datagrams of another session, of a sender without the key, or changed on
//! the way are refused. UDP may lose, duplicate and reorder datagrams: command numbers are
//! strictly increasing within a session ([`crate::CommandSeq`]: an old or repeated one is dropped
//! and counted, never applied), states are kept only when newer; nothing is acknowledged or
//! retransmitted.
//!
//! The host streams [`Setpoint`]s at the smoothing rate (1 kHz by default); the NUC streams
//! [`RobotState`]s at [`STATE_RATE_HZ`] to the host of the session. Without a setpoint for
//! [`NUC_WATCHDOG_MS`] the NUC holds its current commanded pose by itself; a setpoint whose step
//! exceeds the Panda's Cartesian limits ([`PANDA_MAX_LINEAR_VELOCITY`] …) or that leaves the
//! NUC's workspace box is refused and held on ([`Refusal`]).
//!
//! Units are SI (m, rad, m/s, rad/s), poses are in the robot base frame, quaternions are
//! `[x, y, z, w]`. Field and variant order is the wire format (`protocol/README.md` §11): append
//! nothing and reorder nothing without bumping [`NUC_LINK_VERSION`].

use heapless::String;
use serde::{Deserialize, Serialize};

use crate::framing::{CRC_LEN, VERSION_LEN};

#[cfg(feature = "auth")]
pub mod auth;

/// The version byte of every host ↔ NUC datagram, and the `protocol_version` of both hellos.
/// 1 was the unauthenticated link; 2 added the MAC, the nonces, `Bye`'s command number and the
/// refusal fields of [`RobotState`]. The edge link keeps [`crate::PROTOCOL_VERSION`].
pub const NUC_LINK_VERSION: u8 = 2;
/// Bytes of the authentication tag: HMAC-SHA256 truncated to its first 16 bytes.
pub const TAG_LEN: usize = 16;
/// Bytes of each side's session nonce.
pub const NONCE_LEN: usize = 16;
/// A session nonce.
pub type Nonce = [u8; NONCE_LEN];

/// The NUC bridge's default UDP port.
pub const NUC_PORT: u16 = 47_800;
/// How often the NUC reports its [`RobotState`].
pub const STATE_RATE_HZ: u16 = 1000;
/// The NUC's own watchdog: with no setpoint for this long it holds the current pose.
pub const NUC_WATCHDOG_MS: u16 = 50;
/// How far (m) a setpoint may be from the held pose for the NUC to leave a hold and track it
/// again; a farther one is refused with [`ErrorFlags::SETPOINT_REJECTED`], so a host whose
/// plan drifted while the link was down cannot yank the arm. The host re-anchors its smoother
/// on the measured pose and tries again.
pub const RESUME_MAX_DISTANCE_M: f32 = 0.01;
/// The rotational counterpart of [`RESUME_MAX_DISTANCE_M`] (rad).
pub const RESUME_MAX_ANGLE_RAD: f32 = 0.05;

/// The Panda's Cartesian translational velocity limit (m/s, [`crate::panda`]): a setpoint
/// whose step from the last applied one is faster is refused.
pub const PANDA_MAX_LINEAR_VELOCITY: f32 = crate::panda::MAX_LINEAR_VELOCITY as f32;
/// The Panda's Cartesian rotational velocity limit (rad/s).
pub const PANDA_MAX_ANGULAR_VELOCITY: f32 = crate::panda::MAX_ANGULAR_VELOCITY as f32;
/// The Panda's Cartesian translational acceleration limit (m/s²).
pub const PANDA_MAX_LINEAR_ACCELERATION: f32 = crate::panda::MAX_LINEAR_ACCELERATION as f32;
/// The Panda's Cartesian rotational acceleration limit (rad/s²).
pub const PANDA_MAX_ANGULAR_ACCELERATION: f32 = crate::panda::MAX_ANGULAR_ACCELERATION as f32;
/// The shortest time step (s) the step check divides by: libfranka's 1 kHz period. Setpoints
/// that arrive bunched (network jitter) are judged as if 1 ms apart.
pub const STEP_MIN_DT_S: f32 = 0.001;
/// The NUC's default workspace box (m, base frame): the Panda's reach (0.855 m) in x and y,
/// from 0.2 m below the base plate to 1.19 m above it. The bridge (`--workspace-min/-max`)
/// and the emulator ([`RobotState::refusal`] = [`Refusal::Workspace`]) take a tighter one.
pub const DEFAULT_WORKSPACE_MIN: [f32; 3] = [-0.855, -0.855, -0.2];
/// Upper corner of [`DEFAULT_WORKSPACE_MIN`]'s box.
pub const DEFAULT_WORKSPACE_MAX: [f32; 3] = [0.855, 0.855, 1.19];

/// Host → NUC messages. Variant indices on the wire: 0 … 4 in declaration order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum HostToNuc {
    /// 0: offer a session: the NUC answers with [`NucToHost::Hello`] carrying its own nonce.
    /// The session starts (the NUC holds the measured pose, forgets the last command number
    /// and streams states to the sender's address) only when a command authenticated with the
    /// session key of both nonces arrives: a replayed hello opens nothing. Every future
    /// protocol version keeps it as variant 0 with `protocol_version` first.
    Hello(HostHello),
    /// 1: the pose to track now.
    Setpoint(Setpoint),
    /// 2: stop tracking and hold the current commanded pose (idempotent).
    Hold(Hold),
    /// 3: clear a Franka reflex (`panda.recover()`) and hold the pose the arm is at.
    Recover(Hold),
    /// 4: end the session: the NUC holds and stops streaming states. Numbered like every
    /// command, so a captured one cannot be replayed.
    Bye(Hold),
}

/// NUC → host messages. Variant indices on the wire: 0 … 1 in declaration order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum NucToHost {
    /// 0: the answer to [`HostToNuc::Hello`]; same compatibility rule.
    Hello(NucHello),
    /// 1: the robot's state, every 1 / [`STATE_RATE_HZ`] s.
    State(RobotState),
}

/// Opens a session.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct HostHello {
    /// [`PROTOCOL_VERSION`] of the host.
    pub protocol_version: u8,
    /// Host time when sent, µs (echoed in [`NucHello`], a first round-trip estimate).
    pub t_host_us: u64,
    /// The host's fresh random nonce for this session.
    pub host_nonce: Nonce,
}

/// Who the NUC bridge is.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct NucHello {
    /// [`PROTOCOL_VERSION`] of the bridge.
    pub protocol_version: u8,
    /// The [`HostHello::t_host_us`] this answers.
    pub t_host_us: u64,
    /// The [`HostHello::host_nonce`] this answers, echoed.
    pub host_nonce: Nonce,
    /// The NUC's fresh random nonce for this session.
    pub nuc_nonce: Nonce,
    /// What drives the arm, e.g. `"panda-py"` or `"hil-emulated"`.
    pub bridge: String<24>,
    /// Rate of [`RobotState`]s, Hz.
    pub state_rate_hz: u16,
    /// The bridge's watchdog, ms (see [`NUC_WATCHDOG_MS`]).
    pub watchdog_ms: u16,
}

impl NucHello {
    /// The host's check: refuse a bridge that speaks another protocol version.
    pub fn check_version(&self) -> Result<(), NucVersionMismatch> {
        if self.protocol_version == NUC_LINK_VERSION {
            Ok(())
        } else {
            Err(NucVersionMismatch {
                nuc: self.protocol_version,
            })
        }
    }
}

/// The NUC bridge speaks a protocol version this build does not.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error(
    "the NUC bridge speaks avp NUC link v{nuc}, this build speaks v{}; copy the matching nuc/ bridge",
    NUC_LINK_VERSION
)]
pub struct NucVersionMismatch {
    /// The version the bridge announced.
    pub nuc: u8,
}

/// One Cartesian setpoint for the end effector, in the robot base frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Setpoint {
    /// Host command counter, shared with [`Hold`]: 1 for the session's first command, +1 per
    /// command, never wrapping (a host opens a new session first). The NUC drops a command
    /// that is not greater than the last one it applied.
    pub seq: u32,
    /// Host time the setpoint is for, µs.
    pub t_host_us: u64,
    /// End-effector position, m.
    pub position: [f32; 3],
    /// End-effector orientation, unit quaternion `[x, y, z, w]`.
    pub orientation: [f32; 4],
    /// Linear velocity, m/s (feed-forward; a position-only controller may ignore it).
    pub linear_velocity: [f32; 3],
    /// Angular velocity in the base frame, rad/s.
    pub angular_velocity: [f32; 3],
    /// Gripper or hand closure, 0 open … 1 closed.
    pub gripper: f32,
}

impl Setpoint {
    /// Every float is finite and the quaternion has (nearly) unit norm: what a receiver
    /// checks before it moves anything.
    pub fn is_valid(&self) -> bool {
        let floats = self
            .position
            .iter()
            .chain(&self.orientation)
            .chain(&self.linear_velocity)
            .chain(&self.angular_velocity)
            .chain(core::iter::once(&self.gripper));
        let finite = floats.clone().all(|v| v.is_finite());
        let norm2: f32 = self.orientation.iter().map(|v| v * v).sum();
        finite && (norm2 - 1.0).abs() < 1e-3 && (0.0..=1.0).contains(&self.gripper)
    }
}

/// A sequenced command without content ([`HostToNuc::Hold`], [`HostToNuc::Recover`],
/// [`HostToNuc::Bye`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Hold {
    /// Host command counter, shared with [`Setpoint::seq`].
    pub seq: u32,
    /// Host time when sent, µs.
    pub t_host_us: u64,
}

/// What the robot is doing, as the NUC sees it. Wire indices 0 … 3.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RobotMode {
    /// 0: no controller running (before the first Hello, after Bye, or while recovering).
    Idle,
    /// 1: following setpoints.
    Tracking,
    /// 2: holding the last commanded pose (a Hold, the watchdog, or a refused resume).
    Holding,
    /// 3: the robot stopped on an error (a reflex); needs [`HostToNuc::Recover`].
    Error,
}

/// Why the NUC refused the last setpoint it refused ([`RobotState::refusal`]). Wire indices
/// 0 … 6.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Refusal {
    /// 0: none refused in this session.
    #[default]
    None,
    /// 1: not finite, not a unit quaternion, or gripper outside 0 … 1.
    Invalid,
    /// 2: the NUC was not tracking or holding (idle, or in [`RobotMode::Error`]).
    NotReady,
    /// 3: from a hold, farther than [`RESUME_MAX_DISTANCE_M`] / [`RESUME_MAX_ANGLE_RAD`].
    ResumeTooFar,
    /// 4: the step from the last applied setpoint exceeds [`PANDA_MAX_LINEAR_VELOCITY`] or
    /// [`PANDA_MAX_ANGULAR_VELOCITY`] for its time step.
    Velocity,
    /// 5: the change of velocity exceeds [`PANDA_MAX_LINEAR_ACCELERATION`] or
    /// [`PANDA_MAX_ANGULAR_ACCELERATION`] for its time step.
    Acceleration,
    /// 6: outside the NUC's workspace box.
    Workspace,
}

impl Refusal {
    /// A short name for reports.
    pub const fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Invalid => "invalid setpoint",
            Self::NotReady => "not tracking",
            Self::ResumeTooFar => "too far to resume",
            Self::Velocity => "step exceeds the velocity limit",
            Self::Acceleration => "step exceeds the acceleration limit",
            Self::Workspace => "outside the workspace",
        }
    }
}

/// Error bits of [`RobotState::errors`]: a `u32` on the wire (a varint).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ErrorFlags(pub u32);

impl ErrorFlags {
    /// No error.
    pub const NONE: Self = Self(0);
    /// A Franka reflex stopped the arm (collision, force/torque thresholds).
    pub const REFLEX: Self = Self(1 << 0);
    /// Joint position, velocity or torque limit violated.
    pub const JOINT_LIMIT: Self = Self(1 << 1);
    /// Cartesian position, velocity or acceleration limit violated.
    pub const CARTESIAN_LIMIT: Self = Self(1 << 2);
    /// libfranka's communication constraints violated (the NUC missed its 1 kHz deadline).
    pub const COMMUNICATION: Self = Self(1 << 3);
    /// The NUC's watchdog is holding: no setpoint for [`NUC_WATCHDOG_MS`].
    pub const WATCHDOG: Self = Self(1 << 4);
    /// The gripper failed (or is not connected).
    pub const GRIPPER: Self = Self(1 << 5);
    /// The last setpoint was refused (invalid, too far to resume, too fast, outside the
    /// workspace); why is [`RobotState::refusal`]. The NUC holds.
    pub const SETPOINT_REJECTED: Self = Self(1 << 6);
    /// The Cartesian controller is not running (failed to start, or stopped).
    pub const CONTROLLER: Self = Self(1 << 7);
    /// Any other robot error libfranka reported.
    pub const OTHER: Self = Self(1 << 31);

    /// Names of the defined bits, for reports.
    pub const NAMES: [(Self, &'static str); 9] = [
        (Self::REFLEX, "reflex"),
        (Self::JOINT_LIMIT, "joint limit"),
        (Self::CARTESIAN_LIMIT, "cartesian limit"),
        (Self::COMMUNICATION, "communication"),
        (Self::WATCHDOG, "watchdog hold"),
        (Self::GRIPPER, "gripper"),
        (Self::SETPOINT_REJECTED, "setpoint rejected"),
        (Self::CONTROLLER, "controller stopped"),
        (Self::OTHER, "other robot error"),
    ];

    /// Whether every bit of `other` is set.
    pub const fn contains(self, other: Self) -> bool {
        self.0 & other.0 == other.0
    }

    /// Whether no bit is set.
    pub const fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// The union of both.
    pub const fn union(self, other: Self) -> Self {
        Self(self.0 | other.0)
    }

    /// The errors that stop the arm by themselves (everything but the informational
    /// [`Self::WATCHDOG`] and [`Self::SETPOINT_REJECTED`]).
    pub const fn faults(self) -> Self {
        Self(self.0 & !(Self::WATCHDOG.0 | Self::SETPOINT_REJECTED.0))
    }
}

impl core::ops::BitOr for ErrorFlags {
    type Output = Self;
    fn bitor(self, rhs: Self) -> Self {
        self.union(rhs)
    }
}

impl core::ops::BitOrAssign for ErrorFlags {
    fn bitor_assign(&mut self, rhs: Self) {
        *self = self.union(rhs);
    }
}

impl core::fmt::Display for ErrorFlags {
    /// `"reflex, joint limit"`; `"none"` when empty; unnamed bits as `bit N`.
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        if self.is_empty() {
            return f.write_str("none");
        }
        let mut first = true;
        let mut sep = |f: &mut core::fmt::Formatter<'_>| {
            let s = if first { "" } else { ", " };
            first = false;
            f.write_str(s)
        };
        let mut named = 0;
        for (flag, name) in Self::NAMES {
            if self.contains(flag) {
                sep(f)?;
                f.write_str(name)?;
                named |= flag.0;
            }
        }
        for bit in 0..32 {
            if self.0 & !named & (1 << bit) != 0 {
                sep(f)?;
                write!(f, "bit {bit}")?;
            }
        }
        Ok(())
    }
}

/// The robot's state, measured on the NUC, in the robot base frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotState {
    /// NUC state counter: +1 per state sent, wrapping; 0 again after a bridge restart.
    pub seq: u32,
    /// NUC time of the measurement, µs since the bridge started.
    pub t_nuc_us: u64,
    /// [`Setpoint::seq`] of the last command applied (0 before any).
    pub last_command_seq: u32,
    /// That command's `t_host_us`, echoed: host receive time minus this is the command's
    /// round trip through the NUC.
    pub last_command_t_host_us: u64,
    /// Measured end-effector position, m.
    pub position: [f32; 3],
    /// Measured end-effector orientation, unit quaternion `[x, y, z, w]`.
    pub orientation: [f32; 4],
    /// Measured joint positions q1 … q7, rad.
    pub joint_positions: [f32; 7],
    /// Measured gripper or hand closure, 0 open … 1 closed.
    pub gripper: f32,
    /// Current errors.
    pub errors: ErrorFlags,
    /// What the robot is doing (the mode of the NUC's controller).
    pub mode: RobotMode,
    /// Why the last refused setpoint of this session was refused.
    pub refusal: Refusal,
    /// Setpoints refused in this session (any [`Refusal`]).
    pub refused_setpoints: u32,
    /// Datagrams the NUC dropped since it started: not a frame, wrong version, bad MAC, no
    /// session, old or repeated command number, or from another address than the session's.
    pub refused_datagrams: u32,
}

/// Largest postcard encoding of a [`HostToNuc`]: a [`Setpoint`]
/// (tag 1 + seq 5 + t 10 + 3·4 + 4·4 + 3·4 + 3·4 + 4).
pub const HOST_TO_NUC_MAX_SIZE: usize = 72;
/// Largest postcard encoding of a [`NucToHost`]: a [`RobotState`]
/// (tag 1 + seq 5 + t 10 + seq 5 + t 10 + 3·4 + 4·4 + 7·4 + 4 + errors 5 + mode 1 + refusal 1
/// + 5 + 5).
pub const NUC_TO_HOST_MAX_SIZE: usize = 108;

/// Body length (version ‖ postcard ‖ MAC tag ‖ CRC, before COBS) of a datagram whose postcard
/// encoding is at most `max_message` bytes.
pub const fn max_body_len(max_message: usize) -> usize {
    VERSION_LEN + max_message + TAG_LEN + CRC_LEN
}

/// Worst-case datagram length, delimiter included.
pub const fn max_wire_len(max_message: usize) -> usize {
    cobs::max_encoding_length(max_body_len(max_message)) + 1
}

/// The shortest body a receiver accepts: version, a one-byte message, tag, CRC.
pub const MIN_BODY: usize = max_body_len(1);

/// Worst-case datagram of a [`HostToNuc`], delimiter included.
pub const HOST_TO_NUC_MAX_WIRE: usize = max_wire_len(HOST_TO_NUC_MAX_SIZE);
/// Worst-case datagram of a [`NucToHost`], delimiter included.
pub const NUC_TO_HOST_MAX_WIRE: usize = max_wire_len(NUC_TO_HOST_MAX_SIZE);
/// A receive buffer that holds any datagram of this link, either direction, with room to spot
/// an oversize one.
pub const MAX_DATAGRAM: usize = 256;

#[cfg(test)]
mod tests {
    use super::*;

    fn state() -> RobotState {
        RobotState {
            seq: u32::MAX,
            t_nuc_us: u64::MAX,
            last_command_seq: u32::MAX,
            last_command_t_host_us: u64::MAX,
            position: [0.5, -0.1, 0.3],
            orientation: [1.0, 0.0, 0.0, 0.0],
            joint_positions: [0.1; 7],
            gripper: 0.25,
            errors: ErrorFlags(u32::MAX),
            mode: RobotMode::Error,
            refusal: Refusal::Workspace,
            refused_setpoints: u32::MAX,
            refused_datagrams: u32::MAX,
        }
    }

    fn setpoint() -> Setpoint {
        Setpoint {
            seq: u32::MAX,
            t_host_us: u64::MAX,
            position: [0.5, 0.0, 0.3],
            orientation: [0.0, 0.0, 0.0, 1.0],
            linear_velocity: [0.1, 0.0, 0.0],
            angular_velocity: [0.0; 3],
            gripper: 1.0,
        }
    }

    #[test]
    fn widest_messages_match_the_size_constants() {
        let mut buf = [0u8; 256];
        let n = postcard::to_slice(&HostToNuc::Setpoint(setpoint()), &mut buf)
            .unwrap()
            .len();
        assert_eq!(n, HOST_TO_NUC_MAX_SIZE);
        let n = postcard::to_slice(&NucToHost::State(state()), &mut buf)
            .unwrap()
            .len();
        assert_eq!(n, NUC_TO_HOST_MAX_SIZE);
        const { assert!(NUC_TO_HOST_MAX_WIRE <= MAX_DATAGRAM) };
    }

    #[test]
    fn setpoint_validity() {
        assert!(setpoint().is_valid());
        let mut s = setpoint();
        s.position[1] = f32::NAN;
        assert!(!s.is_valid());
        let mut s = setpoint();
        s.orientation = [0.0, 0.0, 0.0, 2.0];
        assert!(!s.is_valid());
        let mut s = setpoint();
        s.gripper = 1.5;
        assert!(!s.is_valid());
    }

    #[test]
    fn error_flags_display_and_faults() {
        use core::fmt::Write;
        let mut s = heapless::String::<96>::new();
        let f = ErrorFlags::REFLEX | ErrorFlags::WATCHDOG | ErrorFlags(1 << 12);
        write!(s, "{f}").unwrap();
        assert_eq!(s.as_str(), "reflex, watchdog hold, bit 12");
        assert_eq!(f.faults(), ErrorFlags::REFLEX | ErrorFlags(1 << 12));
        let mut s = heapless::String::<8>::new();
        write!(s, "{}", ErrorFlags::NONE).unwrap();
        assert_eq!(s.as_str(), "none");
    }
}
