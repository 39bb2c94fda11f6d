//! Safety between the policy and the robot, always on.
//!
//! - [`Workspace`]: the box the end effector must stay in. Targets are clamped into it before
//!   they reach Ruckig and the smoother's governor brakes in time not to leave it (see
//!   [`crate::motion`]).
//! - [`validate_action`]: policy output that is not finite, far out of range, or not a proper
//!   6-D rotation is refused with an [`ActionError`]; the whole chunk is then refused
//!   ([`ChunkError`]) and the robot keeps its previous plan.
//! - [`Watchdog`]: one maximum age per sensor (audio, point cloud, robot state); a stale one
//!   makes the [`Supervisor`] hold the robot still, with a [`HoldReason`] saying why.
//! - [`StopHandle`]: Ctrl-C, `q` or an operator ask for a smooth stop; latched.
//!
//! Nothing here can be turned off from the policy's side: the policy's only way in is
//! [`Supervisor::submit_chunk`], the limits and the box are fixed when the [`Supervisor`] (or
//! [`crate::motion::Smoother`]) is built, and validation, clamping and the governor run inside
//! the smoother itself, so even code that drives a `Smoother` directly gets them.

use std::fmt;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;

use avp_protocol::nuc_link::{ErrorFlags, RobotMode};
use nalgebra::{UnitQuaternion, Vector3};

use crate::motion::rotation::{six_d_to_rotation, SixDError};
use crate::motion::{
    Action, ChunkReport, Pose, Seconds, Setpoint, Smoother, SmootherConfig, SmootherError,
};

/// An axis-aligned box in the robot base frame (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    min: Vector3<f64>,
    max: Vector3<f64>,
}

/// A workspace box that is not one.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("workspace box needs finite min < max on every axis, got min {min:?} max {max:?}")]
pub struct WorkspaceError {
    /// The lower corner given.
    pub min: [f64; 3],
    /// The upper corner given.
    pub max: [f64; 3],
}

impl Workspace {
    /// The box `[min, max]`; every axis needs finite `min < max`.
    pub fn new(min: [f64; 3], max: [f64; 3]) -> Result<Self, WorkspaceError> {
        let ok = (0..3).all(|i| min[i].is_finite() && max[i].is_finite() && min[i] < max[i]);
        if !ok {
            return Err(WorkspaceError { min, max });
        }
        Ok(Self {
            min: Vector3::from(min),
            max: Vector3::from(max),
        })
    }

    /// Lower corner.
    pub fn min(&self) -> Vector3<f64> {
        self.min
    }

    /// Upper corner.
    pub fn max(&self) -> Vector3<f64> {
        self.max
    }

    /// Whether `p` is inside (boundary included), within `tol` metres.
    pub fn contains(&self, p: &Vector3<f64>, tol: f64) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] - tol && p[i] <= self.max[i] + tol)
    }

    /// The nearest point of the box.
    pub fn clamp(&self, p: &Vector3<f64>) -> Vector3<f64> {
        Vector3::from_fn(|i, _| p[i].clamp(self.min[i], self.max[i]))
    }

    /// How far outside the box `p` is along its worst axis (0 inside).
    pub fn excess(&self, p: &Vector3<f64>) -> f64 {
        (0..3)
            .map(|i| (self.min[i] - p[i]).max(p[i] - self.max[i]).max(0.0))
            .fold(0.0, f64::max)
    }
}

impl Default for Workspace {
    /// A table-top box in front of the Panda: x 0.20…0.85 m, y −0.50…0.50 m, z 0.02…0.70 m.
    fn default() -> Self {
        Self {
            min: Vector3::new(0.20, -0.50, 0.02),
            max: Vector3::new(0.85, 0.50, 0.70),
        }
    }
}

/// What counts as plausible policy output. Outside these bounds an action is garbage and is
/// refused; inside them but outside the workspace it is clamped into the box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionBounds {
    /// Farthest a position may lie outside the workspace box (m).
    pub position_margin: f64,
    /// Range of the norm of each 6-D rotation column (a trained policy outputs ≈ 1).
    pub column_norm: (f64, f64),
    /// Smallest sine of the angle between the two 6-D columns.
    pub min_column_sine: f64,
    /// Range of the closure before it is clamped to [0, 1].
    pub closure: (f64, f64),
}

impl Default for ActionBounds {
    /// 0.25 m outside the box, column norms 0.2…5, columns at least ~6° apart, closure
    /// −0.25…1.25.
    fn default() -> Self {
        Self {
            position_margin: 0.25,
            column_norm: (0.2, 5.0),
            min_column_sine: 0.1,
            closure: (-0.25, 1.25),
        }
    }
}

/// Why an action was refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ActionError {
    /// A component is NaN or infinite (components 0–2 position, 3–8 rotation, 9 closure).
    #[error("component {component} is not finite ({value})")]
    NonFinite {
        /// Index in the 10-D action.
        component: usize,
        /// Its value.
        value: f32,
    },
    /// The position is farther outside the workspace than [`ActionBounds::position_margin`].
    #[error("position {position:?} is {excess:.3} m outside the workspace")]
    PositionOutOfRange {
        /// The position (m).
        position: [f64; 3],
        /// Its distance outside the box along the worst axis (m).
        excess: f64,
    },
    /// A 6-D column's norm is outside [`ActionBounds::column_norm`].
    #[error("6-D rotation column {column} has norm {norm:.3}, outside the plausible range")]
    ColumnNorm {
        /// 1 or 2.
        column: u8,
        /// Its norm.
        norm: f64,
    },
    /// The 6-D columns are degenerate.
    #[error(transparent)]
    Rotation(#[from] SixDError),
    /// The closure is outside [`ActionBounds::closure`].
    #[error("closure {value} is out of range")]
    ClosureOutOfRange {
        /// The closure given.
        value: f64,
    },
}

/// An action that passed [`validate_action`], clamped into the workspace.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafeAction {
    /// The target pose, position inside the workspace, closure in [0, 1].
    pub pose: Pose,
    /// Whether position or closure had to be clamped.
    pub clamped: bool,
}

/// Checks one policy action and clamps it into the workspace.
pub fn validate_action(
    action: &Action,
    workspace: &Workspace,
    bounds: &ActionBounds,
) -> Result<SafeAction, ActionError> {
    if let Some((component, &value)) = action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(ActionError::NonFinite { component, value });
    }
    let (position, c1, c2, closure) = avp_protocol::layout::split_vec10(action);
    let excess = workspace.excess(&position);
    if excess > bounds.position_margin {
        return Err(ActionError::PositionOutOfRange {
            position: position.into(),
            excess,
        });
    }
    for (column, c) in [(1u8, c1), (2, c2)] {
        let norm = c.norm();
        if !(bounds.column_norm.0..=bounds.column_norm.1).contains(&norm) {
            return Err(ActionError::ColumnNorm { column, norm });
        }
    }
    let sine = c1.cross(&c2).norm() / (c1.norm() * c2.norm());
    if sine < bounds.min_column_sine {
        return Err(SixDError::Parallel { sine }.into());
    }
    let orientation: UnitQuaternion<f64> = six_d_to_rotation(c1, c2)?;
    if !(bounds.closure.0..=bounds.closure.1).contains(&closure) {
        return Err(ActionError::ClosureOutOfRange { value: closure });
    }
    let inside = workspace.clamp(&position);
    let clamped_closure = closure.clamp(0.0, 1.0);
    Ok(SafeAction {
        pose: Pose::new(inside, orientation, clamped_closure),
        clamped: inside != position || clamped_closure != closure,
    })
}

/// Why a chunk was refused. The robot keeps its previous plan (or keeps holding).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ChunkError {
    /// The chunk has no actions.
    #[error("empty chunk")]
    Empty,
    /// An action failed [`validate_action`].
    #[error("action {index}: {error}")]
    InvalidAction {
        /// Index in the chunk.
        index: usize,
        /// Why.
        error: ActionError,
    },
    /// A timestamp is not finite or not later than the one before.
    #[error("action {index}: timestamp {t:?} is not finite and strictly increasing")]
    BadTime {
        /// Index in the chunk.
        index: usize,
        /// The timestamp.
        t: Seconds,
    },
    /// Every executed action is already in the past.
    #[error("all {dropped} executed actions are stale")]
    AllStale {
        /// How many were dropped.
        dropped: usize,
    },
    /// The supervisor is holding the robot.
    #[error("holding: {0}")]
    Holding(HoldReason),
}

/// A stream whose freshness the [`Watchdog`] checks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Sensor {
    /// Audio frames from the edge.
    Audio,
    /// Point clouds from the camera.
    PointCloud,
    /// Robot states from the NUC.
    RobotState,
}

impl Sensor {
    /// All sensors, in [`Watchdog`] slot order.
    pub const ALL: [Sensor; 3] = [Sensor::Audio, Sensor::PointCloud, Sensor::RobotState];

    fn slot(self) -> usize {
        self as usize
    }
}

impl fmt::Display for Sensor {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Sensor::Audio => "audio",
            Sensor::PointCloud => "point cloud",
            Sensor::RobotState => "robot state",
        })
    }
}

/// Maximum age of each sensor's latest sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WatchdogConfig {
    /// Audio frames (10 ms apart from the edge).
    pub audio: Seconds,
    /// Point clouds (camera at 30 fps, policy at 10 Hz).
    pub point_cloud: Seconds,
    /// Robot states (1 kHz from the NUC).
    pub robot_state: Seconds,
}

impl Default for WatchdogConfig {
    /// 200 ms, 300 ms, 50 ms.
    fn default() -> Self {
        Self {
            audio: Seconds(0.2),
            point_cloud: Seconds(0.3),
            robot_state: Seconds(0.05),
        }
    }
}

impl WatchdogConfig {
    /// The maximum age of `sensor`.
    pub fn max_age(&self, sensor: Sensor) -> Seconds {
        match sensor {
            Sensor::Audio => self.audio,
            Sensor::PointCloud => self.point_cloud,
            Sensor::RobotState => self.robot_state,
        }
    }
}

/// Tracks when each sensor last delivered and says which one is stale.
#[derive(Debug, Clone)]
pub struct Watchdog {
    config: WatchdogConfig,
    started: Seconds,
    last: [Option<Seconds>; 3],
}

impl Watchdog {
    /// A watchdog started at `t`: a sensor that has delivered nothing counts as stale once its
    /// maximum age has passed since `t`.
    pub fn new(config: WatchdogConfig, t: Seconds) -> Self {
        Self {
            config,
            started: t,
            last: [None; 3],
        }
    }

    /// `sensor` delivered a sample stamped `t` (host time of the measurement). Older stamps
    /// than one already seen are ignored.
    pub fn feed(&mut self, sensor: Sensor, t: Seconds) {
        if !t.0.is_finite() {
            return;
        }
        let slot = &mut self.last[sensor.slot()];
        if slot.is_none_or(|last| t.0 > last.0) {
            *slot = Some(t);
        }
    }

    /// Age of `sensor`'s latest sample at `now` (since start if none yet).
    pub fn age(&self, sensor: Sensor, now: Seconds) -> Seconds {
        now - self.last[sensor.slot()].unwrap_or(self.started)
    }

    /// The stalest sensor past its maximum age, if any.
    pub fn check(&self, now: Seconds) -> Result<(), HoldReason> {
        let mut worst: Option<(f64, HoldReason)> = None;
        for sensor in Sensor::ALL {
            let age = self.age(sensor, now);
            let max = self.config.max_age(sensor);
            // A NaN `now` counts as stale: fail safe.
            if age.0.is_nan() || age.0 > max.0 {
                let over = if age.0.is_nan() {
                    f64::INFINITY
                } else {
                    age.0 / max.0
                };
                let reason = match self.last[sensor.slot()] {
                    Some(_) => HoldReason::Stale { sensor, age },
                    None => HoldReason::NeverReceived {
                        sensor,
                        waited: age,
                    },
                };
                if worst.as_ref().is_none_or(|(w, _)| over > *w) {
                    worst = Some((over, reason));
                }
            }
        }
        worst.map_or(Ok(()), |(_, reason)| Err(reason))
    }
}

/// Who asked for a stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopCause {
    /// SIGINT.
    CtrlC,
    /// The `q` key.
    QuitKey,
    /// The orchestration (end of an episode, an operator button).
    Operator,
}

impl fmt::Display for StopCause {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            StopCause::CtrlC => "Ctrl-C",
            StopCause::QuitKey => "q",
            StopCause::Operator => "the operator",
        })
    }
}

/// Why the supervisor holds the robot still.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HoldReason {
    /// A sensor's latest sample is older than its maximum age.
    Stale {
        /// Which.
        sensor: Sensor,
        /// Age of its latest sample.
        age: Seconds,
    },
    /// A sensor has delivered nothing since the start.
    NeverReceived {
        /// Which.
        sensor: Sensor,
        /// Time since the start.
        waited: Seconds,
    },
    /// A stop was requested (latched).
    Stop(StopCause),
    /// The NUC reports robot errors.
    RobotFault(ErrorFlags),
    /// The NUC is not tracking (holding on its own watchdog, idle, or in error).
    RobotNotTracking(RobotMode),
}

impl fmt::Display for HoldReason {
    /// e.g. "robot state stale for 120 ms".
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let ms = |s: &Seconds| (s.0 * 1e3).round();
        match self {
            HoldReason::Stale { sensor, age } => write!(f, "{sensor} stale for {} ms", ms(age)),
            HoldReason::NeverReceived { sensor, waited } => {
                write!(f, "no {sensor} received in {} ms", ms(waited))
            }
            HoldReason::Stop(cause) => write!(f, "stop requested by {cause}"),
            HoldReason::RobotFault(flags) => write!(f, "robot fault: {flags}"),
            HoldReason::RobotNotTracking(mode) => {
                write!(f, "robot controller is {mode:?}, not tracking")
            }
        }
    }
}

/// A cloneable, thread-safe way to request a smooth stop (from a Ctrl-C handler, a key-reading
/// thread, …). Setting it is a single atomic store, so a signal handler may call
/// [`StopHandle::request`].
#[derive(Debug, Clone, Default)]
pub struct StopHandle(Arc<AtomicU8>);

impl StopHandle {
    /// Requests a stop; the first cause wins.
    pub fn request(&self, cause: StopCause) {
        let code = match cause {
            StopCause::CtrlC => 1,
            StopCause::QuitKey => 2,
            StopCause::Operator => 3,
        };
        let _ = self
            .0
            .compare_exchange(0, code, Ordering::SeqCst, Ordering::SeqCst);
    }

    /// The stop requested so far, if any.
    pub fn requested(&self) -> Option<StopCause> {
        match self.0.load(Ordering::SeqCst) {
            1 => Some(StopCause::CtrlC),
            2 => Some(StopCause::QuitKey),
            3 => Some(StopCause::Operator),
            _ => None,
        }
    }

    /// Spawns a thread that requests [`StopCause::QuitKey`] when a line reading `q` arrives on
    /// standard input (a terminal in line mode: `q` then Enter).
    pub fn stop_on_quit_key(&self) -> std::thread::JoinHandle<()> {
        let handle = self.clone();
        std::thread::spawn(move || {
            use std::io::BufRead;
            for line in std::io::stdin().lock().lines() {
                match line {
                    Ok(l) if l.trim().eq_ignore_ascii_case("q") => {
                        handle.request(StopCause::QuitKey);
                        return;
                    }
                    Ok(_) => {}
                    Err(_) => return,
                }
            }
        })
    }
}

/// Everything the supervisor enforces.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SafetyConfig {
    /// Limits, workspace, action bounds, streaming rate.
    pub motion: SmootherConfig,
    /// Sensor maximum ages.
    pub watchdog: WatchdogConfig,
}

/// The one path from policy chunks to setpoints: the smoother plus the watchdog, the stop
/// request and the robot's own error report. While any of them says hold, the robot brakes
/// to rest within its limits and stays there, and chunks are refused; when the condition
/// clears (except a stop, which latches) the next accepted chunk resumes motion.
pub struct Supervisor {
    smoother: Smoother,
    watchdog: Watchdog,
    stop: StopHandle,
    robot_errors: ErrorFlags,
    robot_mode: Option<RobotMode>,
    hold: Option<HoldReason>,
}

impl Supervisor {
    /// A supervisor at rest at `pose` (with its closure) at time `t0`; the watchdog starts at
    /// `t0`.
    pub fn new(config: SafetyConfig, t0: Seconds, pose: Pose) -> Result<Self, SmootherError> {
        Ok(Self {
            smoother: Smoother::new(config.motion, t0, pose)?,
            watchdog: Watchdog::new(config.watchdog, t0),
            stop: StopHandle::default(),
            robot_errors: ErrorFlags::NONE,
            robot_mode: None,
            hold: None,
        })
    }

    /// The handle to request a smooth stop with (clone it into a signal handler).
    pub fn stop_handle(&self) -> StopHandle {
        self.stop.clone()
    }

    /// `sensor` delivered a sample measured at `t`.
    pub fn feed(&mut self, sensor: Sensor, t: Seconds) {
        self.watchdog.feed(sensor, t);
    }

    /// The NUC's latest error flags and controller mode (from its `RobotState`): any fault
    /// holds, and so does a NUC in `Error` or `Idle`.
    pub fn report_robot(&mut self, errors: ErrorFlags, mode: RobotMode) {
        self.robot_errors = errors.faults();
        self.robot_mode = Some(mode);
    }

    /// Hands a policy chunk to the smoother; refused while holding.
    pub fn submit_chunk(
        &mut self,
        chunk: &crate::motion::TimedActions,
    ) -> Result<ChunkReport, ChunkError> {
        if let Some(reason) = self.hold {
            return Err(ChunkError::Holding(reason));
        }
        self.smoother.set_chunk(chunk)
    }

    /// The setpoint for `now`, after the safety checks.
    pub fn step(&mut self, now: Seconds) -> Setpoint {
        self.hold = self.hold_reason_at(now);
        if self.hold.is_some() {
            self.smoother.hold();
        }
        self.smoother.step(now)
    }

    /// Why the robot is held, as of the last [`Self::step`].
    pub fn hold_reason(&self) -> Option<HoldReason> {
        self.hold
    }

    /// The smoother, read-only (statistics, the last setpoint).
    pub fn smoother(&self) -> &Smoother {
        &self.smoother
    }

    fn hold_reason_at(&self, now: Seconds) -> Option<HoldReason> {
        if let Some(cause) = self.stop.requested() {
            return Some(HoldReason::Stop(cause));
        }
        if !self.robot_errors.is_empty() {
            return Some(HoldReason::RobotFault(self.robot_errors));
        }
        if let Some(mode @ (RobotMode::Error | RobotMode::Idle)) = self.robot_mode {
            return Some(HoldReason::RobotNotTracking(mode));
        }
        self.watchdog.check(now).err()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn action(p: [f32; 3]) -> Action {
        [p[0], p[1], p[2], 1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.5]
    }

    #[test]
    fn actions_are_validated_and_clamped() {
        let ws = Workspace::default();
        let b = ActionBounds::default();
        let ok = validate_action(&action([0.5, 0.0, 0.3]), &ws, &b).unwrap();
        assert!(!ok.clamped);
        let c = validate_action(&action([0.5, 0.0, 0.80]), &ws, &b).unwrap();
        assert!(c.clamped && (c.pose.position.z - 0.70).abs() < 1e-12);
        let far = validate_action(&action([0.5, 0.0, 1e6]), &ws, &b);
        assert!(matches!(far, Err(ActionError::PositionOutOfRange { .. })));
        let mut nan = action([0.5, 0.0, 0.3]);
        nan[4] = f32::NAN;
        assert!(matches!(
            validate_action(&nan, &ws, &b),
            Err(ActionError::NonFinite { component: 4, .. })
        ));
        let mut par = action([0.5, 0.0, 0.3]);
        par[6..9].copy_from_slice(&[1.0, 0.01, 0.0]);
        assert!(matches!(
            validate_action(&par, &ws, &b),
            Err(ActionError::Rotation(SixDError::Parallel { .. }))
        ));
        let mut big = action([0.5, 0.0, 0.3]);
        big[9] = 3.0;
        assert!(matches!(
            validate_action(&big, &ws, &b),
            Err(ActionError::ClosureOutOfRange { .. })
        ));
    }

    #[test]
    fn watchdog_reports_the_stalest_sensor() {
        let mut w = Watchdog::new(WatchdogConfig::default(), Seconds(0.0));
        assert!(w.check(Seconds(0.01)).is_ok());
        let never = w.check(Seconds(0.06)).unwrap_err();
        assert_eq!(never.to_string(), "no robot state received in 60 ms");
        for s in Sensor::ALL {
            w.feed(s, Seconds(1.0));
        }
        assert!(w.check(Seconds(1.049)).is_ok());
        let stale = w.check(Seconds(1.12)).unwrap_err();
        assert_eq!(stale.to_string(), "robot state stale for 120 ms");
        assert!(w.check(Seconds(f64::NAN)).is_err());
    }

    #[test]
    fn stop_handle_latches_the_first_cause() {
        let h = StopHandle::default();
        assert_eq!(h.requested(), None);
        h.clone().request(StopCause::QuitKey);
        h.request(StopCause::CtrlC);
        assert_eq!(h.requested(), Some(StopCause::QuitKey));
        assert_eq!(
            HoldReason::Stop(StopCause::CtrlC).to_string(),
            "stop requested by Ctrl-C"
        );
    }

    #[test]
    fn workspace_rejects_empty_boxes() {
        assert!(Workspace::new([0.0; 3], [1.0, 1.0, 0.0]).is_err());
        assert!(Workspace::new([0.0; 3], [1.0, f64::NAN, 1.0]).is_err());
    }
}
