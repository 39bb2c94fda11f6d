//! Messages between the host and the NUC (the real-time PC that drives the Franka Panda), over
//! UDP.
//!
//! One datagram carries exactly one frame of [`crate::framing`] (version ‖ postcard ‖ CRC-32C,
//! COBS, trailing `0x00`). UDP may lose, duplicate and reorder datagrams, so every stream
//! carries a sequence number and each side keeps only what is newer than what it already
//! applied (see [`crate::SeqTracker`]); nothing is acknowledged or retransmitted.
//!
//! The host streams [`Setpoint`]s at the smoothing rate (1 kHz by default); the NUC streams
//! [`RobotState`]s at [`STATE_RATE_HZ`] to whoever sent the last [`HostToNuc::Hello`]. Without a
//! setpoint for [`NUC_WATCHDOG_MS`] the NUC holds its current commanded pose by itself.
//!
//! Units are SI (m, rad, m/s, rad/s), poses are in the robot base frame, quaternions are
//! `[x, y, z, w]`. Field and variant order is the wire format (`protocol/README.md` §11): append
//! nothing and reorder nothing without bumping [`PROTOCOL_VERSION`].

use heapless::String;
use serde::{Deserialize, Serialize};

use crate::framing::{decode_frame, max_wire_len, FrameError};
use crate::PROTOCOL_VERSION;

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

/// Host → NUC messages. Variant indices on the wire: 0 … 4 in declaration order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum HostToNuc {
    /// 0: start (or restart) a session: the NUC answers with [`NucToHost::Hello`], resets its
    /// setpoint sequence tracking and streams states to the sender's address. Every future
    /// protocol version keeps it as variant 0 with `protocol_version` first.
    Hello(HostHello),
    /// 1: the pose to track now.
    Setpoint(Setpoint),
    /// 2: stop tracking and hold the current commanded pose (idempotent).
    Hold(Hold),
    /// 3: clear a Franka reflex (`panda.recover()`) and hold the pose the arm is at.
    Recover(Hold),
    /// 4: end the session: the NUC holds and stops streaming states.
    Bye,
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
}

/// Who the NUC bridge is.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct NucHello {
    /// [`PROTOCOL_VERSION`] of the bridge.
    pub protocol_version: u8,
    /// The [`HostHello::t_host_us`] this answers.
    pub t_host_us: u64,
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
        if self.protocol_version == PROTOCOL_VERSION {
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
    "the NUC bridge speaks avp protocol v{nuc}, this build speaks v{}; copy the matching nuc/ bridge",
    PROTOCOL_VERSION
)]
pub struct NucVersionMismatch {
    /// The version the bridge announced.
    pub nuc: u8,
}

/// One Cartesian setpoint for the end effector, in the robot base frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Setpoint {
    /// Host command counter, shared with [`Hold`]: +1 per command, wrapping. The NUC ignores
    /// a command that is not newer than the last one it applied.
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

/// A sequenced command without content ([`HostToNuc::Hold`], [`HostToNuc::Recover`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Hold {
    /// Host command counter, shared with [`Setpoint::seq`].
    pub seq: u32,
    /// Host time when sent, µs.
    pub t_host_us: u64,
}

/// What the robot is doing, as the NUC sees it. Wire indices 0 … 3.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ControllerMode {
    /// 0: no controller running (before the first Hello, after Bye, or while recovering).
    Idle,
    /// 1: following setpoints.
    Tracking,
    /// 2: holding the last commanded pose (a Hold, the watchdog, or a refused resume).
    Holding,
    /// 3: the robot stopped on an error (a reflex); needs [`HostToNuc::Recover`].
    Error,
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
    /// The last setpoint was refused: invalid, or too far from the held pose to resume.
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
    /// What the controller is doing.
    pub mode: ControllerMode,
}

/// Largest postcard encoding of a [`HostToNuc`]: a [`Setpoint`]
/// (tag 1 + seq 5 + t 10 + 3·4 + 4·4 + 3·4 + 3·4 + 4).
pub const HOST_TO_NUC_MAX_SIZE: usize = 72;
/// Largest postcard encoding of a [`NucToHost`]: a [`RobotState`]
/// (tag 1 + seq 5 + t 10 + seq 5 + t 10 + 3·4 + 4·4 + 7·4 + 4 + errors 5 + mode 1).
pub const NUC_TO_HOST_MAX_SIZE: usize = 97;

/// Worst-case datagram of a [`HostToNuc`], delimiter included.
pub const HOST_TO_NUC_MAX_WIRE: usize = max_wire_len(HOST_TO_NUC_MAX_SIZE);
/// Worst-case datagram of a [`NucToHost`], delimiter included.
pub const NUC_TO_HOST_MAX_WIRE: usize = max_wire_len(NUC_TO_HOST_MAX_SIZE);
/// A receive buffer that holds any datagram of this link, either direction, with room to spot
/// an oversize one.
pub const MAX_DATAGRAM: usize = 256;

/// Decodes one datagram: exactly one frame, its trailing `0x00` optional. In place.
///
/// A datagram that holds anything else (two frames, garbage after the delimiter) is rejected
/// as [`FrameError::Cobs`]: a `0x00` inside a frame is never valid COBS.
pub fn decode_datagram<M: serde::de::DeserializeOwned>(
    datagram: &mut [u8],
) -> Result<M, FrameError> {
    let frame = match datagram.split_last_mut() {
        Some((0, rest)) => rest,
        Some(_) => datagram,
        None => return Err(FrameError::Truncated),
    };
    if frame.len() > MAX_DATAGRAM {
        return Err(FrameError::Oversize);
    }
    // The COBS decoder stops at a zero; a zero before the end means a second frame or garbage.
    if frame.contains(&0) {
        return Err(FrameError::Cobs);
    }
    decode_frame(frame, PROTOCOL_VERSION)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encode;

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
            mode: ControllerMode::Error,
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
    fn datagram_round_trip_with_and_without_delimiter() {
        let mut buf = [0u8; NUC_TO_HOST_MAX_WIRE];
        let n = encode(&NucToHost::State(state()), &mut buf).unwrap();
        assert_eq!(n, NUC_TO_HOST_MAX_WIRE);
        let mut with = buf;
        let got: NucToHost = decode_datagram(&mut with[..n]).unwrap();
        assert_eq!(got, NucToHost::State(state()));
        let mut without = buf;
        let got: NucToHost = decode_datagram(&mut without[..n - 1]).unwrap();
        assert_eq!(got, NucToHost::State(state()));
    }

    #[test]
    fn two_frames_in_one_datagram_are_rejected() {
        let mut buf = [0u8; 2 * HOST_TO_NUC_MAX_WIRE];
        let n = encode(&HostToNuc::Bye, &mut buf).unwrap();
        let m = encode(&HostToNuc::Bye, &mut buf[n..]).unwrap();
        assert!(decode_datagram::<HostToNuc>(&mut buf[..n + m]).is_err());
        assert_eq!(
            decode_datagram::<HostToNuc>(&mut []),
            Err(FrameError::Truncated)
        );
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
