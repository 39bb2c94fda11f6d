//! The configuration file of `avp run` and `avp record` (TOML; every key is documented in
//! `host/examples/robot.toml`).
//!
//! The file is read by serde into the private `file` structs (`deny_unknown_fields`, so a
//! typo is refused with its full name), through `serde_path_to_error`, so that every error
//! names the key it is about (`point_cloud.replay.store: …`); values are then checked (ranges,
//! units, choices) into the typed sections below. Defaults have one owner: the `Default` impls
//! of those sections ([`RunConfig::default`] is what an empty file gives). Relative paths are
//! resolved against the folder of the file.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::de::Error as _;
use serde::{Deserialize, Deserializer};

use crate::motion::{AxisLimits, Limits, Seconds};
use crate::point_cloud::WorkspaceBox;
use crate::safety::{WatchdogConfig, Workspace};

/// A configuration that cannot be used; `key` is the dotted name of the offending key (empty
/// for a file that is not TOML at all).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{file}: {}{message}", if key.is_empty() { String::new() } else { format!("{key}: ") })]
pub struct ConfigError {
    /// The file.
    pub file: String,
    /// Dotted key, e.g. `point_cloud.source`.
    pub key: String,
    /// What is wrong, one line.
    pub message: String,
}

/// Where audio frames come from.
#[derive(Debug, Clone, PartialEq)]
pub enum AudioSource {
    /// The edge board (or the bench's pty) on a serial device; `auto` finds the board.
    Serial {
        /// Device path or `auto`.
        port: String,
    },
    /// A local microphone through the firmware core in process (empty: default device).
    Microphone {
        /// cpal device name.
        device: String,
    },
    /// The wire frames of a recorded episode (`data/audio_mel`, `data/onset*`).
    Replay(ReplaySource),
    /// No audio: only for a policy that does not use it (its watchdog is then off).
    None,
}

/// A recorded episode to replay at the control rate.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplaySource {
    /// The replay buffer.
    pub store: PathBuf,
    /// Episode index.
    pub episode: usize,
    /// Start again at the end (else the stream stops and the watchdog holds the robot).
    pub looping: bool,
}

/// The frame the points of a source are expressed in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CloudFrame {
    /// The robot base frame: no extrinsics applied.
    Base,
    /// The camera frame: `point_cloud.extrinsics` moves them to the base frame.
    Camera,
}

/// Live RealSense settings.
#[derive(Debug, Clone, PartialEq)]
pub struct RealSenseSource {
    /// Serial number of the camera (empty: the only one attached).
    pub serial: String,
    /// Depth stream width, pixels.
    pub width: u32,
    /// Depth stream height, pixels.
    pub height: u32,
    /// Depth stream frame rate.
    pub fps: u32,
}

/// Where point clouds come from.
#[derive(Debug, Clone, PartialEq)]
pub enum CloudSource {
    /// A live D455 (needs the `realsense` cargo feature).
    RealSense(RealSenseSource),
    /// `data/point_cloud` of a recorded episode, base frame, at 10 Hz.
    Replay(ReplaySource),
    /// The bench's simulator over the cloud stream ([`super::cloud_stream`]).
    Sim {
        /// `host:port` of the bench's server.
        address: String,
        /// Frame of the streamed points.
        frame: CloudFrame,
    },
}

/// `[policy]`.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySection {
    /// Checkpoint folder (or a training output folder).
    pub checkpoint: PathBuf,
    /// `cpu`, `cuda`, `cuda:N`.
    pub device: String,
    /// libtorch threads for inference.
    pub threads: usize,
    /// Sampling precision; None: the fastest for the device ([`avp_models::Precision::fastest_for`]).
    pub precision: Option<avp_models::Precision>,
    /// Base seed of the diffusion noise (chunk k uses seed + k).
    pub seed: u64,
}

/// `[control]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlSection {
    /// Setpoints per second to the NUC (500 … 10 000).
    pub stream_rate_hz: f64,
    /// An inference whose chunk arrives later than this after its observation is late.
    pub inference_budget: Seconds,
    /// Stop by itself after this long (None: until Ctrl-C or `q`).
    pub duration: Option<Seconds>,
    /// Control periods (100 ms) between inference requests: 1 re-plans at every tick, N_a
    /// runs each chunk's executed actions to the end first (Diffusion Policy's receding
    /// horizon). A policy with fewer executed actions re-plans when they run out.
    pub replan_every: usize,
}

/// `[audio]`.
#[derive(Debug, Clone, PartialEq)]
pub struct AudioSection {
    /// The source.
    pub source: AudioSource,
    /// Watchdog: maximum age of the newest frame.
    pub max_age: Seconds,
}

/// `[point_cloud]`.
#[derive(Debug, Clone, PartialEq)]
pub struct CloudSection {
    /// The source.
    pub source: CloudSource,
    /// Watchdog: maximum age of the newest cloud.
    pub max_age: Seconds,
    /// Points outside this box (base frame) are cropped.
    pub crop: WorkspaceBox,
    /// Camera → base transform.
    pub extrinsics: Isometry3<f32>,
    /// Points per cloud for `avp record` (`avp run` takes N from the policy).
    pub n_points: usize,
}

/// `[robot]`.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotSection {
    /// `host:port` of the NUC bridge.
    pub nuc: String,
    /// The NUC link's pre-shared key file (64 hex digits, mode 0600); required to connect.
    pub key_file: Option<PathBuf>,
    /// Watchdog: maximum age of the newest robot state.
    pub max_age: Seconds,
    /// The box the end effector stays in.
    pub workspace: Workspace,
    /// Per-axis kinematic limits of the setpoints.
    pub limits: Limits,
}

/// `[log]`.
#[derive(Debug, Clone, PartialEq)]
pub struct LogSection {
    /// The run log (JSON lines), if any.
    pub file: Option<PathBuf>,
    /// The run as a replay buffer (what `avp-hil render` draws), if any.
    pub store: Option<PathBuf>,
    /// Every n-th setpoint goes into the run log.
    pub setpoint_every: u32,
    /// Every wire frame goes into the run log too (100 records a second: off unless asked).
    pub frames: bool,
    /// The live one-line status on stderr.
    pub status: bool,
}

/// `[record]`.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordSection {
    /// The replay buffer to write.
    pub store: PathBuf,
    /// Task name recorded per episode.
    pub task: String,
    /// Container or cabinet variant recorded per episode.
    pub container: String,
    /// Add episodes to an existing store instead of refusing it.
    pub append: bool,
}

/// The whole file.
#[derive(Debug, Clone, PartialEq)]
pub struct RunConfig {
    /// Where it was read from (for messages).
    pub file: String,
    /// `[policy]`, required by `avp run`.
    pub policy: Option<PolicySection>,
    /// `[control]`.
    pub control: ControlSection,
    /// `[audio]`.
    pub audio: AudioSection,
    /// `[point_cloud]`.
    pub point_cloud: CloudSection,
    /// `[robot]`.
    pub robot: RobotSection,
    /// `[log]`.
    pub log: LogSection,
    /// `[record]`, required by `avp record`.
    pub record: Option<RecordSection>,
}

impl RunConfig {
    /// Reads and checks `path`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            file: file.clone(),
            key: String::new(),
            message: format!("cannot read: {e}"),
        })?;
        let base = path.parent().unwrap_or(Path::new(".")).to_path_buf();
        Self::parse(&text, &file, &base)
    }

    /// Parses `text` (named `file` in messages; relative paths against `base`).
    pub fn parse(text: &str, file: &str, base: &Path) -> Result<Self, ConfigError> {
        let ctx = Ctx { file, base };
        let table: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| ctx.err("", syntax_message(text, &e)))?;
        let raw: file::File = serde_path_to_error::deserialize(table).map_err(|e| {
            let key = match e.path().to_string() {
                root if root == "." => String::new(),
                key => key,
            };
            ctx.err(&key, serde_message(e.inner().message()))
        })?;
        raw.check(&ctx)
    }

    /// `[policy]`, or the error `avp run` gives without it.
    pub fn require_policy(&self) -> Result<&PolicySection, ConfigError> {
        self.policy.as_ref().ok_or_else(|| {
            self.error(
                "policy",
                "missing: `avp run` needs [policy] checkpoint = \"…\"",
            )
        })
    }

    /// `[record]`, or the error `avp record` gives without it.
    pub fn require_record(&self) -> Result<&RecordSection, ConfigError> {
        self.record.as_ref().ok_or_else(|| {
            self.error(
                "record",
                "missing: `avp record` needs [record] store = \"…\"",
            )
        })
    }

    /// Refuses what this binary cannot do: a RealSense source without the `realsense` feature.
    pub fn check_build(&self) -> Result<(), ConfigError> {
        let wants_camera = matches!(self.point_cloud.source, CloudSource::RealSense(_));
        if wants_camera && !cfg!(feature = "realsense") {
            return Err(self.error("point_cloud.source", super::realsense::NOT_BUILT));
        }
        Ok(())
    }

    /// The NUC link's pre-shared key from `[robot] key_file`, or a one-line error naming it.
    pub fn robot_key(&self) -> Result<crate::robot_link::Psk, ConfigError> {
        let path = self.robot.key_file.as_ref().ok_or_else(|| {
            self.error(
                "robot.key_file",
                "missing (required): the NUC link is authenticated with a pre-shared key \
                 (`openssl rand -hex 32 > nuc.key; chmod 600 nuc.key`, the same file as the \
                 bridge's --key-file; see nuc/README.md)",
            )
        })?;
        crate::robot_link::load_key(path).map_err(|e| self.error("robot.key_file", e.to_string()))
    }

    /// An error about `key` of this file.
    pub fn error(&self, key: &str, message: impl Into<String>) -> ConfigError {
        ConfigError {
            file: self.file.clone(),
            key: key.into(),
            message: message.into(),
        }
    }

    /// The watchdog's maximum ages (audio off: its watchdog never fires).
    pub fn watchdog(&self) -> WatchdogConfig {
        WatchdogConfig {
            audio: if self.audio.source == AudioSource::None {
                Seconds(f64::INFINITY)
            } else {
                self.audio.max_age
            },
            point_cloud: self.point_cloud.max_age,
            robot_state: self.robot.max_age,
        }
    }
}

/// TOML's multi-line report as one line with its position.
fn syntax_message(text: &str, e: &toml::de::Error) -> String {
    let what = e.message().lines().next().unwrap_or("invalid TOML").trim();
    match e.span() {
        Some(span) => {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            let col = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
            format!("not valid TOML at line {line}, column {col}: {what}")
        }
        None => format!("not valid TOML: {what}"),
    }
}

/// serde's message as one line; an unknown field (a typo) points at the documented keys.
fn serde_message(message: &str) -> String {
    let line = message.lines().next().unwrap_or("invalid").trim();
    match line.strip_prefix("unknown field `") {
        Some(rest) => {
            // "NAME`, expected one of `a`, `b`" (or "there are no fields"): the key is in the
            // path already, so keep only what is expected.
            let expected = rest.split_once("`, ").map_or("", |(_, e)| e);
            format!("unknown key ({expected}; see host/examples/robot.toml)")
        }
        None => line.to_owned(),
    }
}

/// The file being checked: its name for messages, its folder for relative paths.
struct Ctx<'a> {
    file: &'a str,
    base: &'a Path,
}

impl Ctx<'_> {
    fn err(&self, key: &str, message: impl Into<String>) -> ConfigError {
        ConfigError {
            file: self.file.into(),
            key: key.into(),
            message: message.into(),
        }
    }

    fn path(&self, p: String) -> PathBuf {
        let p = PathBuf::from(p);
        if p.is_absolute() {
            p
        } else {
            self.base.join(p)
        }
    }
}

impl Default for RunConfig {
    /// What an empty file gives: no `[policy]`, no `[record]`, every other section at its
    /// defaults.
    fn default() -> Self {
        Self {
            file: "(defaults)".into(),
            policy: None,
            control: ControlSection::default(),
            audio: AudioSection::default(),
            point_cloud: CloudSection::default(),
            robot: RobotSection::default(),
            log: LogSection::default(),
            record: None,
        }
    }
}

impl Default for ControlSection {
    fn default() -> Self {
        Self {
            stream_rate_hz: 1000.0,
            inference_budget: Seconds(0.1),
            duration: None,
            replan_every: 1,
        }
    }
}

impl Default for AudioSection {
    fn default() -> Self {
        Self {
            source: AudioSource::Serial {
                port: AUDIO_PORT.into(),
            },
            max_age: WatchdogConfig::default().audio,
        }
    }
}

impl Default for RealSenseSource {
    fn default() -> Self {
        Self {
            serial: String::new(),
            width: 1280,
            height: 720,
            fps: 30,
        }
    }
}

impl Default for CloudSection {
    fn default() -> Self {
        Self {
            source: CloudSource::RealSense(RealSenseSource::default()),
            max_age: WatchdogConfig::default().point_cloud,
            crop: WorkspaceBox {
                min: [0.15, -0.55, -0.02],
                max: [0.90, 0.55, 0.75],
            },
            extrinsics: Isometry3::identity(),
            n_points: 1024,
        }
    }
}

impl Default for RobotSection {
    fn default() -> Self {
        Self {
            nuc: "172.16.0.2:47800".into(),
            key_file: None,
            max_age: WatchdogConfig::default().robot_state,
            workspace: Workspace::default(),
            limits: Limits::default(),
        }
    }
}

impl Default for LogSection {
    fn default() -> Self {
        Self {
            file: None,
            store: None,
            setpoint_every: 10,
            frames: false,
            status: true,
        }
    }
}

/// Defaults of the keys of a table that is optional or one variant among several.
const AUDIO_PORT: &str = "auto";
const POLICY_DEVICE: &str = "cpu";
const POLICY_THREADS: u64 = 2;
const REPLAY_LOOPS: bool = true;
const SIM_ADDRESS: &str = "127.0.0.1:47900";
const RECORD_TASK: &str = "demo";

/// The file as serde reads it: every key optional (the sections' defaults fill in), every
/// table closed to unknown keys, every leaf a type whose error is one line.
mod file {
    use super::*;

    /// A TOML value read through [`toml::Value`] and turned into `T`, or refused with `must`.
    fn leaf<'de, D: Deserializer<'de>, T>(
        d: D,
        must: impl FnOnce() -> String,
        pick: impl FnOnce(toml::Value) -> Option<T>,
    ) -> Result<T, D::Error> {
        pick(toml::Value::deserialize(d)?).ok_or_else(|| D::Error::custom(must()))
    }

    /// A finite number (an integer is taken as one).
    #[derive(Clone, Copy)]
    pub(super) struct Number(pub f64);

    fn number(v: &toml::Value) -> Option<f64> {
        match v {
            toml::Value::Float(f) if f.is_finite() => Some(*f),
            toml::Value::Integer(i) => Some(*i as f64),
            _ => None,
        }
    }

    impl<'de> Deserialize<'de> for Number {
        fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            leaf(
                d,
                || "must be a finite number".into(),
                |v| number(&v).map(Self),
            )
        }
    }

    /// `K` finite numbers.
    #[derive(Clone, Copy)]
    pub(super) struct Numbers<const K: usize>(pub [f64; K]);

    impl<'de, const K: usize> Deserialize<'de> for Numbers<K> {
        fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            leaf(
                d,
                || format!("must be an array of {K} numbers"),
                |v| {
                    let values: Vec<f64> =
                        v.as_array()?.iter().map(number).collect::<Option<_>>()?;
                    values.try_into().ok().map(Self)
                },
            )
        }
    }

    /// A non-negative integer. TOML integers are signed 64-bit, so this is at most 2⁶³ − 1 (a
    /// seed above that cannot be written: the bench keeps its seeds below, `noise_seed`).
    #[derive(Clone, Copy)]
    pub(super) struct Count(pub u64);

    impl<'de> Deserialize<'de> for Count {
        fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            leaf(
                d,
                || "must be a non-negative integer".into(),
                |v| v.as_integer().and_then(|i| u64::try_from(i).ok()).map(Self),
            )
        }
    }

    /// `true` or `false`.
    #[derive(Clone, Copy)]
    pub(super) struct Flag(pub bool);

    impl<'de> Deserialize<'de> for Flag {
        fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            leaf(
                d,
                || "must be true or false".into(),
                |v| v.as_bool().map(Self),
            )
        }
    }

    /// A string.
    pub(super) struct Text(pub String);

    impl<'de> Deserialize<'de> for Text {
        fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            leaf(
                d,
                || "must be a string".into(),
                |v| match v {
                    toml::Value::String(s) => Some(Self(s)),
                    _ => None,
                },
            )
        }
    }

    fn text(t: Option<Text>, default: &str) -> String {
        t.map_or_else(|| default.to_owned(), |t| t.0)
    }

    fn positive(ctx: &Ctx, key: &str, v: Option<Number>, default: f64) -> Result<f64, ConfigError> {
        match v.map_or(default, |n| n.0) {
            v if v > 0.0 => Ok(v),
            v => Err(ctx.err(key, format!("must be positive, got {v}"))),
        }
    }

    fn within(
        ctx: &Ctx,
        key: &str,
        v: u64,
        range: std::ops::RangeInclusive<u64>,
        unit: &str,
    ) -> Result<u64, ConfigError> {
        if range.contains(&v) {
            Ok(v)
        } else {
            Err(ctx.err(
                key,
                format!(
                    "must be within {}..={}{unit}, got {v}",
                    range.start(),
                    range.end()
                ),
            ))
        }
    }

    fn u32_of(ctx: &Ctx, key: &str, v: Option<Count>, default: u32) -> Result<u32, ConfigError> {
        v.map_or(Ok(default), |c| {
            u32::try_from(c.0)
                .map_err(|_| ctx.err(key, format!("must be at most {}, got {}", u32::MAX, c.0)))
        })
    }

    fn usize_of(ctx: &Ctx, key: &str, v: u64) -> Result<usize, ConfigError> {
        usize::try_from(v).map_err(|_| ctx.err(key, format!("too large, got {v}")))
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, expecting = "a table")]
    pub(super) struct File {
        policy: Option<Policy>,
        #[serde(default)]
        control: Control,
        #[serde(default)]
        audio: Audio,
        #[serde(default)]
        point_cloud: Cloud,
        #[serde(default)]
        robot: Robot,
        #[serde(default)]
        log: Log,
        record: Option<Record>,
    }

    impl File {
        pub(super) fn check(self, ctx: &Ctx) -> Result<RunConfig, ConfigError> {
            Ok(RunConfig {
                file: ctx.file.into(),
                policy: self.policy.map(|p| p.check(ctx)).transpose()?,
                control: self.control.check(ctx)?,
                audio: self.audio.check(ctx)?,
                point_cloud: self.point_cloud.check(ctx)?,
                robot: self.robot.check(ctx)?,
                log: self.log.check(ctx),
                record: self.record.map(|r| r.check(ctx)).transpose()?,
            })
        }
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, expecting = "a table")]
    struct Policy {
        checkpoint: Option<Text>,
        device: Option<Text>,
        threads: Option<Count>,
        precision: Option<Text>,
        seed: Option<Count>,
    }

    impl Policy {
        fn check(self, ctx: &Ctx) -> Result<PolicySection, ConfigError> {
            let checkpoint = self
                .checkpoint
                .ok_or_else(|| ctx.err("policy.checkpoint", "missing (required)"))?;
            let threads = self.threads.map_or(POLICY_THREADS, |t| t.0).max(1);
            Ok(PolicySection {
                checkpoint: ctx.path(checkpoint.0),
                device: text(self.device, POLICY_DEVICE),
                threads: usize_of(ctx, "policy.threads", threads)?,
                precision: self
                    .precision
                    .map(|name| {
                        name.0.parse().map_err(|e: avp_models::ModelError| {
                            ctx.err("policy.precision", e.to_string())
                        })
                    })
                    .transpose()?,
                seed: self.seed.map_or(0, |s| s.0),
            })
        }
    }

    #[derive(Deserialize, Default)]
    #[serde(deny_unknown_fields, expecting = "a table")]
    struct Control {
        stream_rate_hz: Option<Number>,
        inference_budget_s: Option<Number>,
        duration_s: Option<Number>,
        replan_every: Option<Count>,
    }

    impl Control {
        fn check(self, ctx: &Ctx) -> Result<ControlSection, ConfigError> {
            let d = ControlSection::default();
            let key = "control.stream_rate_hz";
            let stream_rate_hz = positive(ctx, key, self.stream_rate_hz, d.stream_rate_hz)?;
            if !(500.0..=10_000.0).contains(&stream_rate_hz) {
                return Err(ctx.err(
                    key,
                    format!("must be within 500..=10000 Hz, got {stream_rate_hz}"),
                ));
            }
            let key = "control.replan_every";
            let replan_every = self.replan_every.map_or(d.replan_every as u64, |c| c.0);
            let replan_every = within(ctx, key, replan_every, 1..=64, " control periods")?;
            Ok(ControlSection {
                stream_rate_hz,
                replan_every: usize_of(ctx, key, replan_every)?,
                inference_budget: Seconds(positive(
                    ctx,
                    "control.inference_budget_s",
                    self.inference_budget_s,
                    d.inference_budget.0,
                )?),
                duration: self
                    .duration_s
                    .map(|v| positive(ctx, "control.duration_s", Some(v), 0.0).map(Seconds))
                    .transpose()?,
            })
        }
    }

    /// `[audio.replay]`, `[point_cloud.replay]`; read (and so checked) whichever source is
    /// chosen, so a typo in an unused table is still reported.
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, expecting = "a table")]
    struct Replay {
        store: Option<Text>,
        episode: Option<Count>,
        #[serde(rename = "loop")]
        looping: Option<Flag>,
    }

    impl Replay {
        fn check(self, ctx: &Ctx, key: &str) -> Result<ReplaySource, ConfigError> {
            let store = self
                .store
                .ok_or_else(|| ctx.err(&format!("{key}.store"), "missing (required)"))?;
            Ok(ReplaySource {
                store: ctx.path(store.0),
                episode: usize_of(
                    ctx,
                    &format!("{key}.episode"),
                    self.episode.map_or(0, |e| e.0),
                )?,
                looping: self.looping.map_or(REPLAY_LOOPS, |l| l.0),
            })
        }
    }

    /// The replay table of the chosen replay source.
    fn chosen(
        ctx: &Ctx,
        key: &str,
        table: Option<ReplaySource>,
    ) -> Result<ReplaySource, ConfigError> {
        table.ok_or_else(|| {
            ctx.err(
                key,
                "missing: the chosen source needs this table (with `store`)",
            )
        })
    }

    #[derive(Deserialize, Default)]
    #[serde(deny_unknown_fields, expecting = "a table")]
    struct Audio {
        source: Option<Text>,
        port: Option<Text>,
        device: Option<Text>,
        replay: Option<Replay>,
        max_age_s: Option<Number>,
    }

    impl Audio {
        fn check(self, ctx: &Ctx) -> Result<AudioSection, ConfigError> {
            let d = AudioSection::default();
            let replay = self
                .replay
                .map(|r| r.check(ctx, "audio.replay"))
                .transpose()?;
            let source = match self.source.as_ref().map_or("serial", |s| s.0.as_str()) {
                "serial" => AudioSource::Serial {
                    port: text(self.port, AUDIO_PORT),
                },
                "microphone" => AudioSource::Microphone {
                    device: text(self.device, ""),
                },
                "replay" => AudioSource::Replay(chosen(ctx, "audio.replay", replay)?),
                "none" => AudioSource::None,
                other => {
                    return Err(ctx.err(
                        "audio.source",
                        format!(
                            "unknown audio source {other:?} (serial, microphone, replay, none)"
                        ),
                    ))
                }
            };
            Ok(AudioSection {
                source,
                max_age: Seconds(positive(
                    ctx,
                    "audio.max_age_s",
                    self.max_age_s,
                    d.max_age.0,
                )?),
            })
        }
    }

    #[derive(Deserialize, Default)]
    #[serde(deny_unknown_fields, expecting = "a table")]
    struct RealSense {
        serial: Option<Text>,
        width: Option<Count>,
        height: Option<Count>,
        fps: Option<Count>,
    }

    impl RealSense {
        fn check(self, ctx: &Ctx) -> Result<RealSenseSource, ConfigError> {
            let d = RealSenseSource::default();
            Ok(RealSenseSource {
                serial: text(self.serial, &d.serial),
                width: u32_of(ctx, "point_cloud.realsense.width", self.width, d.width)?,
                height: u32_of(ctx, "point_cloud.realsense.height", self.height, d.height)?,
                fps: u32_of(ctx, "point_cloud.realsense.fps", self.fps, d.fps)?,
            })
        }
    }

    #[derive(Deserialize, Default)]
    #[serde(deny_unknown_fields, expecting = "a table")]
    struct Sim {
        address: Option<Text>,
        frame: Option<Text>,
    }

    impl Sim {
        fn check(self, ctx: &Ctx) -> Result<CloudSource, ConfigError> {
            let frame = match self.frame.as_ref().map_or("base", |f| f.0.as_str()) {
                "base" => CloudFrame::Base,
                "camera" => CloudFrame::Camera,
                other => {
                    return Err(ctx.err(
                        "point_cloud.sim.frame",
                        format!("must be \"base\" or \"camera\", got {other:?}"),
                    ))
                }
            };
            Ok(CloudSource::Sim {
                address: text(self.address, SIM_ADDRESS),
                frame,
            })
        }
    }

    #[derive(Deserialize, Default)]
    #[serde(deny_unknown_fields, expecting = "a table")]
    struct Cloud {
        source: Option<Text>,
        max_age_s: Option<Number>,
        crop_min: Option<Numbers<3>>,
        crop_max: Option<Numbers<3>>,
        n_points: Option<Count>,
        #[serde(default)]
        extrinsics: Extrinsics,
        #[serde(default)]
        realsense: RealSense,
        replay: Option<Replay>,
        #[serde(default)]
        sim: Sim,
    }

    impl Cloud {
        fn check(self, ctx: &Ctx) -> Result<CloudSection, ConfigError> {
            let d = CloudSection::default();
            // Every source's table is checked, whichever is chosen.
            let realsense = self.realsense.check(ctx)?;
            let replay = self
                .replay
                .map(|r| r.check(ctx, "point_cloud.replay"))
                .transpose()?;
            let sim = self.sim.check(ctx)?;
            let source = match self.source.as_ref().map_or("realsense", |s| s.0.as_str()) {
                "realsense" => CloudSource::RealSense(realsense),
                "replay" => CloudSource::Replay(chosen(ctx, "point_cloud.replay", replay)?),
                "sim" => sim,
                other => {
                    return Err(ctx.err(
                        "point_cloud.source",
                        format!("unknown point-cloud source {other:?} (realsense, replay, sim)"),
                    ))
                }
            };
            let crop_min = self.crop_min.map_or(d.crop.min, |n| n.0.map(|v| v as f32));
            let crop_max = self.crop_max.map_or(d.crop.max, |n| n.0.map(|v| v as f32));
            if (0..3).any(|i| crop_min[i] >= crop_max[i]) {
                return Err(ctx.err("point_cloud.crop_max", "must exceed crop_min on every axis"));
            }
            let n_points = match self.n_points.map_or(d.n_points as u64, |n| n.0) {
                0 => return Err(ctx.err("point_cloud.n_points", "must be at least 1")),
                n => usize_of(ctx, "point_cloud.n_points", n)?,
            };
            Ok(CloudSection {
                source,
                max_age: Seconds(positive(
                    ctx,
                    "point_cloud.max_age_s",
                    self.max_age_s,
                    d.max_age.0,
                )?),
                crop: WorkspaceBox {
                    min: crop_min,
                    max: crop_max,
                },
                extrinsics: self.extrinsics.check(ctx)?,
                n_points,
            })
        }
    }

    #[derive(Deserialize, Default)]
    #[serde(deny_unknown_fields, expecting = "a table")]
    struct Extrinsics {
        translation: Option<Numbers<3>>,
        rotation_xyzw: Option<Numbers<4>>,
    }

    impl Extrinsics {
        fn check(self, ctx: &Ctx) -> Result<Isometry3<f32>, ConfigError> {
            let t = self.translation.map_or([0.0; 3], |n| n.0);
            let [x, y, z, w] = self.rotation_xyzw.map_or([0.0, 0.0, 0.0, 1.0], |n| n.0);
            let q = Quaternion::new(w, x, y, z);
            if (q.norm() - 1.0).abs() > 1e-3 {
                return Err(ctx.err(
                    "point_cloud.extrinsics.rotation_xyzw",
                    format!("must be a unit quaternion, norm is {:.4}", q.norm()),
                ));
            }
            Ok(Isometry3::from_parts(
                Translation3::new(t[0] as f32, t[1] as f32, t[2] as f32),
                UnitQuaternion::from_quaternion(q).cast::<f32>(),
            ))
        }
    }

    #[derive(Deserialize, Default)]
    #[serde(deny_unknown_fields, expecting = "a table")]
    struct Robot {
        nuc: Option<Text>,
        key_file: Option<Text>,
        max_age_s: Option<Number>,
        workspace_min: Option<Numbers<3>>,
        workspace_max: Option<Numbers<3>>,
        #[serde(default)]
        limits: AxisTable,
    }

    impl Robot {
        fn check(self, ctx: &Ctx) -> Result<RobotSection, ConfigError> {
            let d = RobotSection::default();
            let min = self.workspace_min.map_or(d.workspace.min().into(), |n| n.0);
            let max = self.workspace_max.map_or(d.workspace.max().into(), |n| n.0);
            let workspace = Workspace::new(min, max)
                .map_err(|e| ctx.err("robot.workspace_max", e.to_string()))?;
            Ok(RobotSection {
                nuc: text(self.nuc, &d.nuc),
                key_file: self.key_file.map(|p| ctx.path(p.0)),
                max_age: Seconds(positive(
                    ctx,
                    "robot.max_age_s",
                    self.max_age_s,
                    d.max_age.0,
                )?),
                workspace,
                limits: self.limits.check(ctx, d.limits)?,
            })
        }
    }

    /// `[robot.limits]`: per group, `[velocity, acceleration, jerk]`.
    #[derive(Deserialize, Default)]
    #[serde(deny_unknown_fields, expecting = "a table")]
    struct AxisTable {
        translation: Option<Numbers<3>>,
        rotation: Option<Numbers<3>>,
        gripper: Option<Numbers<3>>,
    }

    impl AxisTable {
        fn check(self, ctx: &Ctx, d: Limits) -> Result<Limits, ConfigError> {
            let axis = |v: Option<Numbers<3>>, d: AxisLimits| {
                v.map_or(d, |Numbers([v, a, j])| AxisLimits::new(v, a, j))
            };
            let limits = Limits {
                translation: axis(self.translation, d.translation),
                rotation: axis(self.rotation, d.rotation),
                gripper: axis(self.gripper, d.gripper),
            };
            limits.validate().map_err(|e| {
                let group = match e {
                    crate::motion::LimitsError::Invalid { group, .. }
                    | crate::motion::LimitsError::AbovePanda { group, .. } => group,
                };
                ctx.err(&format!("robot.limits.{group}"), e.to_string())
            })?;
            Ok(limits)
        }
    }

    #[derive(Deserialize, Default)]
    #[serde(deny_unknown_fields, expecting = "a table")]
    struct Log {
        file: Option<Text>,
        store: Option<Text>,
        setpoint_every: Option<Count>,
        frames: Option<Flag>,
        status: Option<Flag>,
    }

    impl Log {
        fn check(self, ctx: &Ctx) -> LogSection {
            let d = LogSection::default();
            LogSection {
                file: self.file.map(|p| ctx.path(p.0)),
                store: self.store.map(|p| ctx.path(p.0)),
                // 0 logs every setpoint too; beyond u32 is "never" either way.
                setpoint_every: self.setpoint_every.map_or(d.setpoint_every, |n| {
                    n.0.clamp(1, u64::from(u32::MAX)) as u32
                }),
                frames: self.frames.map_or(d.frames, |f| f.0),
                status: self.status.map_or(d.status, |f| f.0),
            }
        }
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, expecting = "a table")]
    struct Record {
        store: Option<Text>,
        task: Option<Text>,
        container: Option<Text>,
        append: Option<Flag>,
        action: Option<Text>,
    }

    impl Record {
        fn check(self, ctx: &Ctx) -> Result<RecordSection, ConfigError> {
            let store = self
                .store
                .ok_or_else(|| ctx.err("record.store", "missing (required)"))?;
            if let Some(a) = self.action.filter(|a| a.0 != "next_pose") {
                return Err(ctx.err(
                    "record.action",
                    format!(
                        "only \"next_pose\" (kinesthetic teaching) is supported, got {:?}",
                        a.0
                    ),
                ));
            }
            Ok(RecordSection {
                store: ctx.path(store.0),
                task: text(self.task, RECORD_TASK),
                container: text(self.container, ""),
                append: self.append.is_some_and(|a| a.0),
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<RunConfig, ConfigError> {
        RunConfig::parse(text, "robot.toml", Path::new("/cfg"))
    }

    #[test]
    fn defaults_and_relative_paths() {
        let c = parse("[policy]\ncheckpoint = \"runs/p\"\n").unwrap();
        assert_eq!(
            c.require_policy().unwrap().checkpoint,
            Path::new("/cfg/runs/p")
        );
        assert_eq!(
            c.audio.source,
            AudioSource::Serial {
                port: "auto".into()
            }
        );
        assert_eq!(c.control.stream_rate_hz, 1000.0);
        assert!(c.record.is_none());
        assert!(c.require_record().is_err());
    }

    #[test]
    fn the_example_file_is_valid() {
        let text = include_str!("../../examples/robot.toml");
        let c = parse(text).unwrap();
        assert!(c.require_policy().is_ok() && c.require_record().is_ok());
        assert_eq!(c.robot.workspace, Workspace::default());
        assert_eq!(c.robot.limits, Limits::default());
        assert_eq!(c.watchdog(), WatchdogConfig::default());
    }

    #[test]
    fn the_policy_precision_is_parsed_or_refused() {
        let c = parse("[policy]\ncheckpoint = \"p\"\nprecision = \"bf16\"\n").unwrap();
        let p = c.require_policy().unwrap();
        assert_eq!(p.precision, Some(avp_models::Precision::Bf16));
        let c = parse("[policy]\ncheckpoint = \"p\"\n").unwrap();
        assert_eq!(c.require_policy().unwrap().precision, None);
        let e = parse("[policy]\ncheckpoint = \"p\"\nprecision = \"fp8\"\n").unwrap_err();
        assert_eq!(e.key, "policy.precision");
        assert!(e.to_string().contains("int8"), "names the known ones: {e}");
    }

    #[test]
    fn logging_frames_is_asked_for_or_refused_in_one_line() {
        assert!(!parse("").unwrap().log.frames, "off by default");
        assert!(parse("[log]\nframes = true\n").unwrap().log.frames);
        let e = parse("[log]\nframes = \"yes\"\n").unwrap_err();
        assert_eq!(e.key, "log.frames");
        assert_eq!(
            e.to_string(),
            "robot.toml: log.frames: must be true or false"
        );
    }

    #[test]
    fn an_empty_file_is_the_defaults() {
        let c = parse("").unwrap();
        assert_eq!(
            c,
            RunConfig {
                file: "robot.toml".into(),
                ..RunConfig::default()
            }
        );
        assert_eq!(c.watchdog(), WatchdogConfig::default());
    }

    #[test]
    fn seeds_take_every_non_negative_toml_integer() {
        let seed = |v: &str| parse(&format!("[policy]\ncheckpoint = \"p\"\nseed = {v}\n"));
        assert_eq!(
            seed("9223372036854775807").unwrap().policy.unwrap().seed,
            i64::MAX as u64
        );
        let e = seed("-1").unwrap_err();
        assert_eq!(
            e.to_string(),
            "robot.toml: policy.seed: must be a non-negative integer"
        );
        // Beyond TOML's signed 64-bit integers: refused by the TOML parser, still one line.
        let e = seed("9223372036854775808").unwrap_err();
        assert!(e.message.starts_with("not valid TOML at line 3"), "{e}");
    }

    #[test]
    fn unknown_keys_and_wrong_types_are_refused_by_their_full_name() {
        let e = parse("[robot.limits]\nspeed = 1\n").unwrap_err();
        assert_eq!(e.key, "robot.limits.speed");
        assert!(e.message.starts_with("unknown key (expected one of `translation`, `rotation`, `gripper`; see host/examples/robot.toml)"), "{e}");
        let e = parse("colour = 1\n").unwrap_err();
        assert_eq!(e.key, "colour");
        let e = parse("[point_cloud.realsense]\nwidth = \"wide\"\n").unwrap_err();
        assert_eq!(
            e.to_string(),
            "robot.toml: point_cloud.realsense.width: must be a non-negative integer"
        );
        let e = parse("[point_cloud.realsense]\nwidth = 4294967296\n").unwrap_err();
        assert_eq!(e.key, "point_cloud.realsense.width");
        let e = parse("[robot]\nworkspace_min = [0, 0]\n").unwrap_err();
        assert_eq!(
            e.to_string(),
            "robot.toml: robot.workspace_min: must be an array of 3 numbers"
        );
        let e = parse("[control]\nstream_rate_hz = nan\n").unwrap_err();
        assert_eq!(
            e.to_string(),
            "robot.toml: control.stream_rate_hz: must be a finite number"
        );
        let e = parse("audio = 3\n").unwrap_err();
        assert_eq!(e.key, "audio");
        assert!(e.message.contains("expected a table"), "{e}");
        // A typo in the table of a source not chosen is still a typo.
        let e = parse("[audio.replay]\nstore = \"s\"\nepisdoe = 2\n").unwrap_err();
        assert_eq!(e.key, "audio.replay.episdoe");
        let e = parse("[policy]\ndevice = \"cpu\"\n").unwrap_err();
        assert_eq!(
            e.to_string(),
            "robot.toml: policy.checkpoint: missing (required)"
        );
    }

    /// Every answer to a mangled file is a config or one line naming the file: the example
    /// with one value replaced by a value of any TOML type, or a line dropped or repeated.
    #[test]
    fn a_mangled_example_is_parsed_or_refused_in_one_line() {
        use proptest::prelude::*;
        use proptest::test_runner::{Config, TestRunner};
        let lines: Vec<&str> = include_str!("../../examples/robot.toml").lines().collect();
        let values = prop::sample::select(vec![
            "0",
            "-1",
            "1",
            "9223372036854775807",
            "-9223372036854775808",
            "4294967296",
            "1e308",
            "-0.0",
            "nan",
            "inf",
            "\"\"",
            "\"x\"",
            "\"none\"",
            "\"replay\"",
            "\"sim\"",
            "\"camera\"",
            "true",
            "[]",
            "[1, 2]",
            "[0, 0, 0]",
            "[0, 0, 0, 0]",
            "[1, \"a\", 2]",
            "{ store = \"s\" }",
            "1979-05-27",
            "[[1]]",
        ]);
        let edit = (0..lines.len(), 0..3u8, values);
        let mut runner = TestRunner::new(Config {
            cases: 2000,
            failure_persistence: None,
            ..Config::default()
        });
        runner
            .run(&prop::collection::vec(edit, 1..4), |edits| {
                let mut text: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
                for (i, kind, value) in edits {
                    let i = i % text.len();
                    match kind {
                        0 => {
                            if let Some((key, _)) = text[i].split_once('=') {
                                text[i] = format!("{key}= {value}");
                            }
                        }
                        1 => drop(text.remove(i)),
                        _ => text.insert(i, text[i].clone()),
                    }
                }
                if let Err(e) = parse(&text.join("\n")) {
                    let line = e.to_string();
                    prop_assert!(
                        !line.contains('\n') && line.starts_with("robot.toml: "),
                        "{line:?}"
                    );
                    prop_assert!(!e.message.is_empty());
                }
                Ok(())
            })
            .unwrap();
    }

    #[test]
    fn errors_name_the_key() {
        let e = parse("[point_cloud]\nsource = \"kinect\"\n").unwrap_err();
        assert_eq!(e.key, "point_cloud.source");
        assert!(
            e.to_string()
                .starts_with("robot.toml: point_cloud.source: unknown"),
            "{e}"
        );
        let e = parse("[robot]\nnuc = \"x\"\nmax_age = 1\n").unwrap_err();
        assert_eq!(e.key, "robot.max_age");
        let e = parse("[robot.limits]\ntranslation = [5.0, 1.0, 1.0]\n").unwrap_err();
        assert_eq!(e.key, "robot.limits.translation");
        let e = parse("[point_cloud]\nsource = \"replay\"\n").unwrap_err();
        assert_eq!(e.key, "point_cloud.replay");
        let e = parse("[point_cloud.replay]\nstore = \"s\"\nepisode = -1\n").unwrap_err();
        assert_eq!(e.key, "point_cloud.replay.episode");
        let e = parse("[control\n").unwrap_err();
        assert!(e.message.contains("line 1"), "{e}");
        assert!(!e.to_string().contains('\n'));
    }
}
