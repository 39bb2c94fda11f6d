//! The configuration file of `avp run` and `avp record` (TOML; every key is documented in
//! `host/examples/robot.toml`).
//!
//! Parsing walks the TOML tree by hand rather than through serde so that every error names
//! the key it is about (`point_cloud.replay.store: …`) and unknown keys (typos) are refused
//! with their full name. Relative paths are resolved against the folder of the file.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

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
        let table: toml::Table = text.parse().map_err(|e: toml::de::Error| ConfigError {
            file: file.into(),
            key: String::new(),
            message: syntax_message(text, &e),
        })?;
        let ctx = Ctx { file, base };
        let root = Section::root(&ctx, &table);
        let config = Self {
            file: file.into(),
            policy: root.opt_table("policy")?.map(|s| policy(&s)).transpose()?,
            control: control(&root.table_or_empty("control")?)?,
            audio: audio(&root.table_or_empty("audio")?)?,
            point_cloud: point_cloud(&root.table_or_empty("point_cloud")?)?,
            robot: robot(&root.table_or_empty("robot")?)?,
            log: log(&root.table_or_empty("log")?)?,
            record: root.opt_table("record")?.map(|s| record(&s)).transpose()?,
        };
        root.finish()?;
        Ok(config)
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

struct Ctx<'a> {
    file: &'a str,
    base: &'a Path,
}

/// One table of the file, remembering which keys were read so that the rest can be refused.
struct Section<'a> {
    ctx: &'a Ctx<'a>,
    prefix: String,
    table: &'a toml::Table,
    used: std::cell::RefCell<BTreeSet<String>>,
}

static EMPTY: std::sync::OnceLock<toml::Table> = std::sync::OnceLock::new();

impl<'a> Section<'a> {
    fn root(ctx: &'a Ctx<'a>, table: &'a toml::Table) -> Self {
        Self {
            ctx,
            prefix: String::new(),
            table,
            used: Default::default(),
        }
    }

    fn key(&self, key: &str) -> String {
        if self.prefix.is_empty() {
            key.into()
        } else {
            format!("{}.{key}", self.prefix)
        }
    }

    fn err(&self, key: &str, message: impl Into<String>) -> ConfigError {
        ConfigError {
            file: self.ctx.file.into(),
            key: self.key(key),
            message: message.into(),
        }
    }

    fn get(&self, key: &str) -> Option<&'a toml::Value> {
        self.used.borrow_mut().insert(key.into());
        self.table.get(key)
    }

    fn opt_table(&self, key: &str) -> Result<Option<Section<'a>>, ConfigError> {
        match self.get(key) {
            None => Ok(None),
            Some(toml::Value::Table(t)) => Ok(Some(Section {
                ctx: self.ctx,
                prefix: self.key(key),
                table: t,
                used: Default::default(),
            })),
            Some(_) => Err(self.err(key, "must be a table")),
        }
    }

    fn table_or_empty(&self, key: &str) -> Result<Section<'a>, ConfigError> {
        Ok(self.opt_table(key)?.unwrap_or_else(|| Section {
            ctx: self.ctx,
            prefix: self.key(key),
            table: EMPTY.get_or_init(toml::Table::new),
            used: Default::default(),
        }))
    }

    fn opt_str(&self, key: &str) -> Result<Option<&'a str>, ConfigError> {
        match self.get(key) {
            None => Ok(None),
            Some(toml::Value::String(s)) => Ok(Some(s)),
            Some(_) => Err(self.err(key, "must be a string")),
        }
    }

    fn str_or(&self, key: &str, default: &str) -> Result<String, ConfigError> {
        Ok(self.opt_str(key)?.unwrap_or(default).to_owned())
    }

    fn opt_path(&self, key: &str) -> Result<Option<PathBuf>, ConfigError> {
        Ok(self.opt_str(key)?.map(|p| {
            let p = Path::new(p);
            if p.is_absolute() {
                p.to_path_buf()
            } else {
                self.ctx.base.join(p)
            }
        }))
    }

    fn required_path(&self, key: &str) -> Result<PathBuf, ConfigError> {
        self.opt_path(key)?
            .ok_or_else(|| self.err(key, "missing (required)"))
    }

    fn opt_f64(&self, key: &str) -> Result<Option<f64>, ConfigError> {
        match self.get(key) {
            None => Ok(None),
            Some(toml::Value::Float(v)) if v.is_finite() => Ok(Some(*v)),
            Some(toml::Value::Integer(v)) => Ok(Some(*v as f64)),
            Some(_) => Err(self.err(key, "must be a finite number")),
        }
    }

    fn positive(&self, key: &str, default: f64) -> Result<f64, ConfigError> {
        let v = self.opt_f64(key)?.unwrap_or(default);
        if v > 0.0 {
            Ok(v)
        } else {
            Err(self.err(key, format!("must be positive, got {v}")))
        }
    }

    fn int(&self, key: &str, default: u64) -> Result<u64, ConfigError> {
        match self.get(key) {
            None => Ok(default),
            Some(toml::Value::Integer(v)) if *v >= 0 => Ok(*v as u64),
            Some(_) => Err(self.err(key, "must be a non-negative integer")),
        }
    }

    fn bool(&self, key: &str, default: bool) -> Result<bool, ConfigError> {
        match self.get(key) {
            None => Ok(default),
            Some(toml::Value::Boolean(b)) => Ok(*b),
            Some(_) => Err(self.err(key, "must be true or false")),
        }
    }

    fn floats<const K: usize>(
        &self,
        key: &str,
        default: [f64; K],
    ) -> Result<[f64; K], ConfigError> {
        let Some(value) = self.get(key) else {
            return Ok(default);
        };
        let bad = || self.err(key, format!("must be an array of {K} numbers"));
        let array = value.as_array().ok_or_else(bad)?;
        if array.len() != K {
            return Err(bad());
        }
        let mut out = [0.0; K];
        for (o, v) in out.iter_mut().zip(array) {
            *o = match v {
                toml::Value::Float(f) if f.is_finite() => *f,
                toml::Value::Integer(i) => *i as f64,
                _ => return Err(bad()),
            };
        }
        Ok(out)
    }

    /// Refuses keys nobody read (typos), naming the first.
    fn finish(&self) -> Result<(), ConfigError> {
        let used = self.used.borrow();
        match self.table.keys().find(|k| !used.contains(*k)) {
            Some(k) => Err(self.err(k, "unknown key (see host/examples/robot.toml)")),
            None => Ok(()),
        }
    }
}

fn policy(s: &Section) -> Result<PolicySection, ConfigError> {
    let out = PolicySection {
        checkpoint: s.required_path("checkpoint")?,
        device: s.str_or("device", "cpu")?,
        threads: s.int("threads", 2)?.max(1) as usize,
        precision: s
            .opt_str("precision")?
            .map(|name| {
                name.parse()
                    .map_err(|e: avp_models::ModelError| s.err("precision", e.to_string()))
            })
            .transpose()?,
        seed: s.int("seed", 0)?,
    };
    s.finish()?;
    Ok(out)
}

fn control(s: &Section) -> Result<ControlSection, ConfigError> {
    let stream_rate_hz = s.positive("stream_rate_hz", 1000.0)?;
    if !(500.0..=10_000.0).contains(&stream_rate_hz) {
        return Err(s.err(
            "stream_rate_hz",
            format!("must be within 500..=10000 Hz, got {stream_rate_hz}"),
        ));
    }
    let replan_every = s.int("replan_every", 1)?;
    if !(1..=64).contains(&replan_every) {
        return Err(s.err(
            "replan_every",
            format!("must be within 1..=64 control periods, got {replan_every}"),
        ));
    }
    let out = ControlSection {
        stream_rate_hz,
        replan_every: replan_every as usize,
        inference_budget: Seconds(s.positive("inference_budget_s", 0.1)?),
        duration: s
            .opt_f64("duration_s")?
            .map(|d| {
                if d > 0.0 {
                    Ok(Seconds(d))
                } else {
                    Err(s.err("duration_s", format!("must be positive, got {d}")))
                }
            })
            .transpose()?,
    };
    s.finish()?;
    Ok(out)
}

/// The `key` table of a replay source, if present (checked whichever source is chosen, so a
/// typo in an unused table is still reported).
fn replay(s: &Section, key: &str) -> Result<Option<ReplaySource>, ConfigError> {
    let Some(r) = s.opt_table(key)? else {
        return Ok(None);
    };
    let out = ReplaySource {
        store: r.required_path("store")?,
        episode: r.int("episode", 0)? as usize,
        looping: r.bool("loop", true)?,
    };
    r.finish()?;
    Ok(Some(out))
}

fn chosen<T>(s: &Section, key: &str, table: Option<T>) -> Result<T, ConfigError> {
    table.ok_or_else(|| {
        s.err(
            key,
            "missing: the chosen source needs this table (with `store`)",
        )
    })
}

fn audio(s: &Section) -> Result<AudioSection, ConfigError> {
    let port = s.str_or("port", "auto")?;
    let device = s.str_or("device", "")?;
    let replay = replay(s, "replay")?;
    let source = match s.str_or("source", "serial")?.as_str() {
        "serial" => AudioSource::Serial { port },
        "microphone" => AudioSource::Microphone { device },
        "replay" => AudioSource::Replay(chosen(s, "replay", replay)?),
        "none" => AudioSource::None,
        other => {
            return Err(s.err(
                "source",
                format!("unknown audio source {other:?} (serial, microphone, replay, none)"),
            ))
        }
    };
    let out = AudioSection {
        source,
        max_age: Seconds(s.positive("max_age_s", WatchdogConfig::default().audio.0)?),
    };
    s.finish()?;
    Ok(out)
}

fn realsense(s: &Section) -> Result<RealSenseSource, ConfigError> {
    let r = s.table_or_empty("realsense")?;
    let src = RealSenseSource {
        serial: r.str_or("serial", "")?,
        width: r.int("width", 1280)? as u32,
        height: r.int("height", 720)? as u32,
        fps: r.int("fps", 30)? as u32,
    };
    r.finish()?;
    Ok(src)
}

fn sim(s: &Section) -> Result<CloudSource, ConfigError> {
    let r = s.table_or_empty("sim")?;
    let frame = match r.str_or("frame", "base")?.as_str() {
        "base" => CloudFrame::Base,
        "camera" => CloudFrame::Camera,
        other => {
            return Err(r.err(
                "frame",
                format!("must be \"base\" or \"camera\", got {other:?}"),
            ))
        }
    };
    let src = CloudSource::Sim {
        address: r.str_or("address", "127.0.0.1:47900")?,
        frame,
    };
    r.finish()?;
    Ok(src)
}

fn point_cloud(s: &Section) -> Result<CloudSection, ConfigError> {
    let (rs, replay, sim) = (realsense(s)?, replay(s, "replay")?, sim(s)?);
    let source = match s.str_or("source", "realsense")?.as_str() {
        "realsense" => CloudSource::RealSense(rs),
        "replay" => CloudSource::Replay(chosen(s, "replay", replay)?),
        "sim" => sim,
        other => {
            return Err(s.err(
                "source",
                format!("unknown point-cloud source {other:?} (realsense, replay, sim)"),
            ))
        }
    };
    let crop_min = s.floats("crop_min", [0.15, -0.55, -0.02])?;
    let crop_max = s.floats("crop_max", [0.90, 0.55, 0.75])?;
    if (0..3).any(|i| crop_min[i] >= crop_max[i]) {
        return Err(s.err("crop_max", "must exceed crop_min on every axis"));
    }
    let out = CloudSection {
        source,
        max_age: Seconds(s.positive("max_age_s", WatchdogConfig::default().point_cloud.0)?),
        crop: WorkspaceBox {
            min: crop_min.map(|v| v as f32),
            max: crop_max.map(|v| v as f32),
        },
        extrinsics: extrinsics(&s.table_or_empty("extrinsics")?)?,
        n_points: match s.int("n_points", 1024)? {
            0 => return Err(s.err("n_points", "must be at least 1")),
            n => n as usize,
        },
    };
    s.finish()?;
    Ok(out)
}

fn extrinsics(s: &Section) -> Result<Isometry3<f32>, ConfigError> {
    let t = s.floats("translation", [0.0; 3])?;
    let [x, y, z, w] = s.floats("rotation_xyzw", [0.0, 0.0, 0.0, 1.0])?;
    let q = Quaternion::new(w, x, y, z);
    if (q.norm() - 1.0).abs() > 1e-3 {
        return Err(s.err(
            "rotation_xyzw",
            format!("must be a unit quaternion, norm is {:.4}", q.norm()),
        ));
    }
    s.finish()?;
    Ok(Isometry3::from_parts(
        Translation3::new(t[0] as f32, t[1] as f32, t[2] as f32),
        UnitQuaternion::from_quaternion(q).cast::<f32>(),
    ))
}

fn robot(s: &Section) -> Result<RobotSection, ConfigError> {
    let ws = Workspace::default();
    let min = s.floats("workspace_min", ws.min().into())?;
    let max = s.floats("workspace_max", ws.max().into())?;
    let workspace = Workspace::new(min, max).map_err(|e| s.err("workspace_max", e.to_string()))?;
    let out = RobotSection {
        nuc: s.str_or("nuc", "172.16.0.2:47800")?,
        key_file: s.opt_path("key_file")?,
        max_age: Seconds(s.positive("max_age_s", WatchdogConfig::default().robot_state.0)?),
        workspace,
        limits: limits(&s.table_or_empty("limits")?)?,
    };
    s.finish()?;
    Ok(out)
}

fn limits(s: &Section) -> Result<Limits, ConfigError> {
    let d = Limits::default();
    let axis = |key: &str, d: AxisLimits| -> Result<AxisLimits, ConfigError> {
        let [v, a, j] = s.floats(key, [d.velocity, d.acceleration, d.jerk])?;
        Ok(AxisLimits::new(v, a, j))
    };
    let limits = Limits {
        translation: axis("translation", d.translation)?,
        rotation: axis("rotation", d.rotation)?,
        gripper: axis("gripper", d.gripper)?,
    };
    if let Err(e) = limits.validate() {
        let group = match e {
            crate::motion::LimitsError::Invalid { group, .. }
            | crate::motion::LimitsError::AbovePanda { group, .. } => group,
        };
        return Err(s.err(group, e.to_string()));
    }
    s.finish()?;
    Ok(limits)
}

fn log(s: &Section) -> Result<LogSection, ConfigError> {
    let out = LogSection {
        file: s.opt_path("file")?,
        store: s.opt_path("store")?,
        setpoint_every: s.int("setpoint_every", 10)?.clamp(1, u64::from(u32::MAX)) as u32,
        frames: s.bool("frames", false)?,
        status: s.bool("status", true)?,
    };
    s.finish()?;
    Ok(out)
}

fn record(s: &Section) -> Result<RecordSection, ConfigError> {
    let out = RecordSection {
        store: s.required_path("store")?,
        task: s.str_or("task", "demo")?,
        container: s.str_or("container", "")?,
        append: s.bool("append", false)?,
    };
    if let Some(a) = s.opt_str("action")? {
        if a != "next_pose" {
            return Err(s.err(
                "action",
                format!("only \"next_pose\" (kinesthetic teaching) is supported, got {a:?}"),
            ));
        }
    }
    s.finish()?;
    Ok(out)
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
