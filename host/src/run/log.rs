//! The run log: JSON lines, one object per line, each with a `"type"` and the host time `"t"`
//! (s). `avp run --plot LOG --out DIR` draws it, the bench reads it back ([`read`]); any
//! JSON-lines reader can too. [`Record`] is the format: the writer ([`RunLog`]) serialises it
//! and the readers deserialise it, so a field renamed on one side is a compile error on the
//! other, not a silently empty plot.
//!
//! | type | when | fields |
//! |---|---|---|
//! | `start` | once | `config`, `audio`, `point_cloud`, `nuc`, `policy` (checkpoint or null), `stream_rate_hz` |
//! | `chunk` | each inference | `id`, `t_obs`, `latency_s`, `late`, `accepted`, `dropped_stale`, `error` (why refused, or null), `actions` (`[t, x, y, z, closure]` per executed action) |
//! | `setpoint` | every `log.setpoint_every`-th setpoint | `p` (m), `q` (x, y, z, w), `g`, `v` (m/s), `mode`, `measured` (m, or null), `hold` (reason or null) |
//! | `onset` | a frame with an onset flag arrives (`t`: its arrival) | `frame_t` (its host time from the edge clock mapping), `seq`, `strength` |
//! | `frame` | every wire frame as it arrives (`t`: its arrival), only with `log.frames = true` (100 a second) | `frame_t` (as for `onset`), `seq`, `mel` (the 64 quantised log-Mel codes as on the wire) |
//! | `hold` / `resume` | hold starts / clears | `reason` (`hold` only) |
//! | `skipped` | ticks passed during an inference | `ticks` |
//! | `not_ready` | an observation could not be built | `missing` |
//! | `re_anchor` | the NUC refused to resume; plan restarted at the measured pose | |
//! | `audio_restart` | the audio source restarted | |
//! | `status` | every second | `rate_hz`, `latency_ms`, `ages_ms` (audio, point cloud, robot; null: none yet), `hold`, `line` (the status line as printed) |
//! | `end` | once | `stats` and `smoother` (the controller's and the smoother's counters, as text), `error` (why the run failed, or null) |
//!
//! JSON has no NaN: the numbers that can be non-finite (`rate_hz`, `strength`, a refused
//! chunk's `actions`) are null then; every other number is finite by construction.
//!
//! Reading ([`read`]): a record type this build does not know is [`Record::Other`] (skipped by
//! the readers: a newer writer's log still reads); a known type with a field missing or of the
//! wrong type is [`LogError::Malformed`] with its line. The one exception is a last line cut
//! off when the run was killed (no newline, its JSON unfinished): it is left out and reported
//! in [`Contents::cut_off`], since what the log has before it is still worth reading.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::controller::{ChunkOutcome, Event};
use crate::motion::{Seconds, Setpoint};

/// A run log being written.
pub struct RunLog {
    out: BufWriter<File>,
    /// One line, serialised whole before it is written: a record that fails to serialise
    /// leaves no half line behind.
    line: Vec<u8>,
}

fn round(v: f64, digits: i32) -> f64 {
    let k = 10f64.powi(digits);
    (v * k).round() / k
}

/// `v` rounded, or None (null) where it is not finite.
fn finite(v: f64, digits: i32) -> Option<f64> {
    v.is_finite().then(|| round(v, digits))
}

impl RunLog {
    /// Creates (or truncates) the file.
    pub fn create(path: &Path) -> std::io::Result<Self> {
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)?;
        }
        Ok(Self {
            out: BufWriter::new(File::create(path)?),
            line: Vec::new(),
        })
    }

    /// Writes one record, its time rounded to the microsecond.
    pub fn record(&mut self, mut record: Record) {
        if let Some(t) = record.t_mut() {
            *t = round(*t, 6);
        }
        self.line.clear();
        // A full disk must not stop the robot: the log is best effort.
        if serde_json::to_writer(&mut self.line, &record).is_ok() {
            self.line.push(b'\n');
            let _ = self.out.write_all(&self.line);
        }
    }

    /// Writes a controller event.
    pub fn event(&mut self, event: &Event) {
        let record = match event {
            Event::Chunk(o) => chunk(o),
            Event::Hold { t, reason } => Record::Hold {
                t: t.0,
                reason: reason.to_string(),
            },
            Event::Resume { t } => Record::Resume { t: t.0 },
            Event::SkippedTicks { t, ticks } => Record::Skipped {
                t: t.0,
                ticks: *ticks,
            },
            Event::NotReady { t, missing } => Record::NotReady {
                t: t.0,
                missing: missing.to_string(),
            },
            Event::ReAnchored { t } => Record::ReAnchor { t: t.0 },
            Event::AudioRestarted { t } => Record::AudioRestart { t: t.0 },
        };
        self.record(record);
    }

    /// Writes the arrival of an onset frame (end-to-end latency is measured from these).
    pub fn onset(&mut self, arrived: Seconds, f: &crate::edge_link::TimedFrame) {
        self.record(Record::Onset {
            t: arrived.0,
            frame_t: round(f.t_host_us as f64 * 1e-6, 6),
            seq: f.frame.seq,
            strength: finite(f64::from(f.frame.onset_strength), 3),
        });
    }

    /// Writes a wire frame as it arrived (`log.frames = true`): what the policy heard.
    pub fn frame(&mut self, arrived: Seconds, f: &crate::edge_link::TimedFrame) {
        self.record(Record::Frame(FrameLine {
            t: arrived.0,
            frame_t: round(f.t_host_us as f64 * 1e-6, 6),
            seq: f.frame.seq,
            mel: f.frame.mel_q.to_vec(),
        }));
    }

    /// Writes a setpoint with the measured position and the hold reason.
    pub fn setpoint(&mut self, sp: &Setpoint, measured: Option<[f64; 3]>, hold: Option<String>) {
        let p = sp.pose.position;
        let q = sp.pose.orientation.coords;
        let v = sp.velocity.linear;
        self.record(Record::Setpoint {
            t: sp.t.0,
            p: [p.x, p.y, p.z].map(|x| round(x, 6)),
            q: [q.x, q.y, q.z, q.w].map(|x| round(x, 6)),
            g: round(sp.pose.closure, 5),
            v: [v.x, v.y, v.z].map(|x| round(x, 5)),
            mode: format!("{:?}", sp.mode),
            measured: measured.map(|m| m.map(|x| round(x, 6))),
            hold,
        });
    }

    /// Flushes to the file.
    pub fn flush(&mut self) {
        let _ = self.out.flush();
    }
}

impl Drop for RunLog {
    fn drop(&mut self) {
        self.flush();
    }
}

fn chunk(o: &ChunkOutcome) -> Record {
    let actions = o
        .actions
        .actions
        .iter()
        .map(|a| {
            [
                finite(a.t.0, 6),
                finite(f64::from(a.action[0]), 6),
                finite(f64::from(a.action[1]), 6),
                finite(f64::from(a.action[2]), 6),
                finite(f64::from(a.action[9]), 6),
            ]
        })
        .collect();
    let (accepted, dropped_stale, error) = match &o.result {
        Ok(r) => (true, r.dropped_stale, None),
        Err(e) => (false, 0, Some(e.to_string())),
    };
    Record::Chunk {
        t: (o.t_obs + o.latency).0,
        id: o.id,
        t_obs: round(o.t_obs.0, 6),
        latency_s: round(o.latency.0, 6),
        late: o.late,
        accepted,
        dropped_stale,
        error,
        actions,
    }
}

/// One line of a run log (the table in this module's documentation); `t` is the host time (s).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Record {
    /// The run started.
    Start {
        t: f64,
        /// The configuration file.
        config: String,
        /// What the audio and the point clouds come from.
        audio: String,
        point_cloud: String,
        /// The NUC's address.
        nuc: String,
        /// The policy checkpoint.
        policy: Option<String>,
        stream_rate_hz: f64,
    },
    /// An inference's outcome, at its answer's arrival `t`.
    Chunk {
        t: f64,
        /// The request it answers.
        id: u64,
        t_obs: f64,
        latency_s: f64,
        late: bool,
        accepted: bool,
        /// Actions the smoother dropped as already past.
        dropped_stale: usize,
        /// Why it was refused.
        error: Option<String>,
        /// `[t, x, y, z, closure]` per executed action (null: not finite).
        actions: Vec<[Option<f64>; 5]>,
    },
    /// A setpoint: position (m), orientation (x, y, z, w), closure, velocity (m/s), motion
    /// mode, measured position, hold reason.
    Setpoint {
        t: f64,
        p: [f64; 3],
        q: [f64; 4],
        g: f64,
        v: [f64; 3],
        mode: String,
        measured: Option<[f64; 3]>,
        hold: Option<String>,
    },
    /// An onset frame arrived at `t`; `frame_t` is its host time from the edge clock mapping.
    Onset {
        t: f64,
        frame_t: f64,
        seq: u32,
        /// Onset strength (null: not finite).
        strength: Option<f64>,
    },
    /// A wire frame.
    Frame(FrameLine),
    /// A hold starts.
    Hold { t: f64, reason: String },
    /// A hold clears.
    Resume { t: f64 },
    /// Control ticks passed during an inference.
    Skipped { t: f64, ticks: u64 },
    /// An observation could not be built.
    NotReady { t: f64, missing: String },
    /// The plan restarted at the measured pose.
    ReAnchor { t: f64 },
    /// The audio source restarted.
    AudioRestart { t: f64 },
    /// The once-a-second status.
    Status {
        t: f64,
        /// Setpoints streamed per second (null: not measured yet).
        rate_hz: Option<f64>,
        latency_ms: f64,
        /// Ages of the newest audio frame, point cloud and robot state (null: none yet).
        ages_ms: [Option<f64>; 3],
        hold: Option<String>,
        /// The status line as printed.
        line: String,
    },
    /// The run ended.
    End {
        t: f64,
        /// The controller's and the smoother's counters (their `Debug` text).
        stats: String,
        smoother: String,
        /// Why the run failed.
        error: Option<String>,
    },
    /// A type this build does not know (never written).
    #[serde(other, skip_serializing)]
    Other,
}

impl Record {
    /// The record's host time (None for [`Record::Other`]).
    pub fn t(&self) -> Option<f64> {
        match self {
            Record::Start { t, .. }
            | Record::Chunk { t, .. }
            | Record::Setpoint { t, .. }
            | Record::Onset { t, .. }
            | Record::Frame(FrameLine { t, .. })
            | Record::Hold { t, .. }
            | Record::Resume { t }
            | Record::Skipped { t, .. }
            | Record::NotReady { t, .. }
            | Record::ReAnchor { t }
            | Record::AudioRestart { t }
            | Record::Status { t, .. }
            | Record::End { t, .. } => Some(*t),
            Record::Other => None,
        }
    }

    fn t_mut(&mut self) -> Option<&mut f64> {
        match self {
            Record::Start { t, .. }
            | Record::Chunk { t, .. }
            | Record::Setpoint { t, .. }
            | Record::Onset { t, .. }
            | Record::Frame(FrameLine { t, .. })
            | Record::Hold { t, .. }
            | Record::Resume { t }
            | Record::Skipped { t, .. }
            | Record::NotReady { t, .. }
            | Record::ReAnchor { t }
            | Record::AudioRestart { t }
            | Record::Status { t, .. }
            | Record::End { t, .. } => Some(t),
            Record::Other => None,
        }
    }
}

/// A `frame` record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameLine {
    /// Arrival (host time, s).
    pub t: f64,
    /// The frame's host time from the edge clock mapping (s).
    pub frame_t: f64,
    /// Edge sequence number.
    pub seq: u32,
    /// The quantised log-Mel codes as on the wire.
    pub mel: Vec<u8>,
}

/// A run log read back.
#[derive(Debug, Clone, PartialEq)]
pub struct Contents {
    /// Its records, in order (unknown types as [`Record::Other`]).
    pub records: Vec<Record>,
    /// The line number (from 1) of a last line cut off mid-record, left out.
    pub cut_off: Option<usize>,
}

/// Why a run log could not be read.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// The file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A line is not a record of the run log.
    #[error("{}: line {line}{}: {message}", path.display(), column.map(|c| format!(", column {c}")).unwrap_or_default())]
    Malformed {
        /// The file.
        path: PathBuf,
        /// Line number, from 1.
        line: usize,
        /// Column in it, from 1, where the JSON itself is broken (None: the line is JSON but
        /// not a record, e.g. a field missing).
        column: Option<usize>,
        /// What is wrong (`missing field ...`, `expected ...`).
        message: String,
    },
}

/// Reads a run log: every line a [`Record`] (blank lines aside), bar a cut-off last line.
pub fn read(path: &Path) -> Result<Contents, LogError> {
    let text = std::fs::read_to_string(path).map_err(|source| LogError::Io {
        path: path.into(),
        source,
    })?;
    let lines: Vec<&str> = text.lines().collect();
    let mut records = Vec::with_capacity(lines.len());
    for (i, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str(line) {
            Ok(r) => records.push(r),
            Err(e) if e.is_eof() && i + 1 == lines.len() && !text.ends_with('\n') => {
                return Ok(Contents {
                    records,
                    cut_off: Some(i + 1),
                });
            }
            Err(e) => {
                // serde_json's message ends with its own position, in the one line it saw.
                let text = e.to_string();
                let own = format!(" at line {} column {}", e.line(), e.column());
                return Err(LogError::Malformed {
                    path: path.into(),
                    line: i + 1,
                    column: (e.line() > 0).then_some(e.column()),
                    message: text.strip_suffix(&own).unwrap_or(&text).to_string(),
                });
            }
        }
    }
    Ok(Contents {
        records,
        cut_off: None,
    })
}

/// Most frames lost in a row that are still filled in by sequence number; a larger jump (an
/// edge that restarted) is placed by time instead.
const MAX_SEQ_GAP: u32 = 1000;

/// The frames' codes on their 10 ms grid of edge time, and the time of the grid's first frame
/// on the caller's clock (`time` says when a frame's first sample was, on it): a frame lost on
/// the way (a gap in `seq`) becomes silence (code 0), so the ones after keep their time.
///
/// The grid is anchored at the median of the frames' own times less their places on the grid,
/// not at the first frame's time: frames that queued up before the host connected arrive in a
/// burst, stamped while the edge clock mapping is still settling (on the bench, the first
/// 0.6 s of frames came up to 0.4 s late).
pub fn frame_grid<'a>(
    frames: impl IntoIterator<Item = &'a FrameLine>,
    time: impl Fn(&FrameLine) -> f64,
) -> (f64, Vec<Vec<u8>>) {
    let hop_s = avp_edge::HOP_US as f64 * 1e-6;
    let mut grid: Vec<Vec<u8>> = Vec::new();
    let mut anchors = Vec::new();
    let mut prev: Option<&FrameLine> = None;
    for f in frames {
        if let Some(p) = prev {
            let by_seq = f.seq.wrapping_sub(p.seq);
            let step = if (1..=MAX_SEQ_GAP).contains(&by_seq) {
                by_seq as usize
            } else {
                ((f.frame_t - p.frame_t) / hop_s).round().max(1.0) as usize
            };
            grid.extend(std::iter::repeat_n(vec![0; f.mel.len()], step - 1));
        }
        anchors.push(time(f) - grid.len() as f64 * hop_s);
        grid.push(f.mel.clone());
        prev = Some(f);
    }
    anchors.sort_by(f64::total_cmp);
    let t0 = anchors.get(anchors.len() / 2).copied().unwrap_or(0.0);
    (t0, grid)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::edge_link::{FrameRecord, TimedFrame};

    fn frame(seq: u32, t_host_us: u64, code: u8) -> TimedFrame {
        let mel_q = [code; avp_edge::N_MELS];
        TimedFrame {
            t_host_us,
            t_rx_us: t_host_us,
            frame: FrameRecord {
                seq,
                t_edge_us: t_host_us,
                mel_q,
                mel_db: mel_q.map(avp_edge::quant::dequantise),
                onset_strength: 0.0,
                onset_us: None,
                dsp_epoch: 0,
            },
        }
    }

    /// A start record as the runner writes it.
    pub(crate) fn start(t: f64) -> Record {
        Record::Start {
            t,
            config: "robot.toml".into(),
            audio: "edge /dev/ttyACM0".into(),
            point_cloud: "replay".into(),
            nuc: "172.16.0.2:47800".into(),
            policy: None,
            stream_rate_hz: 1000.0,
        }
    }

    #[test]
    fn frames_holds_and_chunks_parse_back() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.jsonl");
        let mut log = RunLog::create(&path).unwrap();
        log.record(start(1.0));
        let mut f = frame(7, 1_234_567, 200);
        f.frame.mel_q[5] = 3;
        log.frame(Seconds(1.2355), &f);
        log.record(Record::Hold {
            t: 1.3,
            reason: "audio stale for 210 ms".into(),
        });
        log.record(Record::Resume { t: 1.5 });
        drop(log);
        // A record type from a newer writer, between the hold and the resume.
        let text = std::fs::read_to_string(&path).unwrap();
        let mut lines: Vec<&str> = text.lines().collect();
        lines.insert(3, r#"{"type":"grip_force","t":1.4,"newtons":2.5}"#);
        std::fs::write(&path, lines.join("\n") + "\n").unwrap();
        let records = read(&path).unwrap().records;
        assert_eq!(records[0], start(1.0));
        let Record::Frame(line) = &records[1] else {
            panic!("not a frame: {:?}", records[1]);
        };
        assert_eq!((line.t, line.frame_t, line.seq), (1.2355, 1.234567, 7));
        assert_eq!(line.mel, f.frame.mel_q.to_vec());
        assert_eq!(
            records[2],
            Record::Hold {
                t: 1.3,
                reason: "audio stale for 210 ms".into()
            }
        );
        assert_eq!(records[3], Record::Other);
        assert_eq!(records[4].t(), Some(1.5));
    }

    fn setpoint(t: f64, x: f64) -> Setpoint {
        use crate::motion::{MotionMode, Pose, Twist};
        use nalgebra::{UnitQuaternion, Vector3};
        Setpoint {
            t: Seconds(t),
            pose: Pose::new(
                Vector3::new(x, 0.0, 0.3),
                UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
                0.25,
            ),
            velocity: Twist {
                linear: Vector3::new(0.01, 0.0, 0.0),
                angular: Vector3::zeros(),
            },
            acceleration: Twist::default(),
            gripper_velocity: 0.0,
            gripper_acceleration: 0.0,
            mode: MotionMode::Tracking,
        }
    }

    /// One of every record the writer writes, through its own methods where it has them.
    pub(crate) fn write_every_kind(path: &Path) {
        use super::super::controller::Rejection;
        use crate::motion::ruckig_smoother::ChunkReport;
        use crate::motion::TimedActions;
        use crate::safety::{HoldReason, Sensor};
        let mut log = RunLog::create(path).unwrap();
        log.record(start(10.0));
        log.setpoint(&setpoint(10.1, 0.5), Some([0.5, 0.0, 0.3]), None);
        let chunk = |id, t_obs: f64, action: f32, result| {
            Event::Chunk(ChunkOutcome {
                id,
                t_obs: Seconds(t_obs),
                latency: Seconds(0.05),
                late: false,
                actions: TimedActions::uniform(Seconds(t_obs + 0.1), Seconds(0.1), &[[action; 10]]),
                result,
            })
        };
        let report = ChunkReport {
            executed: 1,
            dropped_stale: 0,
            clamped: 0,
            ignored: 0,
        };
        log.event(&chunk(1, 10.1, 0.5, Ok(report)));
        // A refused chunk of NaNs: its actions are null, and the line still reads.
        log.event(&chunk(
            2,
            10.12,
            f32::NAN,
            Err(Rejection::Policy("NaN".into())),
        ));
        let stale = HoldReason::Stale {
            sensor: Sensor::Audio,
            age: Seconds(0.21),
        };
        log.event(&Event::Hold {
            t: Seconds(10.2),
            reason: stale,
        });
        let mut f = frame(3, 10_250_000, 120);
        f.frame.onset_strength = 6.5;
        f.frame.onset_us = Some(10_250_000);
        log.frame(Seconds(10.254), &f);
        log.onset(Seconds(10.254), &f);
        log.event(&Event::SkippedTicks {
            t: Seconds(10.26),
            ticks: 4,
        });
        log.event(&Event::NotReady {
            t: Seconds(10.27),
            missing: super::super::observation::NotReady::PointCloud,
        });
        log.event(&Event::ReAnchored { t: Seconds(10.28) });
        log.event(&Event::AudioRestarted { t: Seconds(10.29) });
        log.record(Record::Status {
            t: 10.3,
            rate_hz: None,
            latency_ms: 50.0,
            ages_ms: [Some(4.0), None, Some(1.0)],
            hold: Some(stale.to_string()),
            line: "holding".into(),
        });
        log.setpoint(&setpoint(10.35, 0.51), None, Some(stale.to_string()));
        log.event(&Event::Resume { t: Seconds(10.4) });
        log.record(Record::End {
            t: 10.5,
            stats: "ControllerStats { .. }".into(),
            smoother: "SmootherStats { .. }".into(),
            error: None,
        });
    }

    #[test]
    fn every_record_the_writer_writes_reads_back() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.jsonl");
        write_every_kind(&path);
        let text = std::fs::read_to_string(&path).unwrap();
        let contents = read(&path).unwrap();
        assert_eq!(contents.cut_off, None);
        let r = &contents.records;
        assert_eq!(r.len(), text.lines().count(), "one record a line");
        assert!(!r.contains(&Record::Other), "{r:?}");
        let kinds: Vec<&str> = text.lines().map(|l| l.split('"').nth(3).unwrap()).collect();
        assert_eq!(
            kinds,
            [
                "start",
                "setpoint",
                "chunk",
                "chunk",
                "hold",
                "frame",
                "onset",
                "skipped",
                "not_ready",
                "re_anchor",
                "audio_restart",
                "status",
                "setpoint",
                "resume",
                "end"
            ],
            "type first, names as documented"
        );
        assert_eq!(r[0], start(10.0));
        let Record::Setpoint {
            t,
            p,
            q,
            g,
            v,
            mode,
            measured,
            hold,
        } = &r[1]
        else {
            panic!("{:?}", r[1]);
        };
        assert_eq!(
            (*t, *p, *g, *v),
            (10.1, [0.5, 0.0, 0.3], 0.25, [0.01, 0.0, 0.0])
        );
        assert_eq!(*q, [1.0, 0.0, 0.0, 0.0]);
        assert_eq!(
            (mode.as_str(), *measured, hold),
            ("Tracking", Some([0.5, 0.0, 0.3]), &None)
        );
        let Record::Chunk {
            t,
            id,
            t_obs,
            latency_s,
            accepted,
            error,
            actions,
            ..
        } = &r[2]
        else {
            panic!("{:?}", r[2]);
        };
        assert_eq!(
            (*t, *id, *t_obs, *latency_s, *accepted),
            (10.15, 1, 10.1, 0.05, true)
        );
        assert_eq!(
            (error, actions.as_slice()),
            (
                &None,
                &[[Some(10.2), Some(0.5), Some(0.5), Some(0.5), Some(0.5)]][..]
            )
        );
        let Record::Chunk {
            accepted,
            error,
            actions,
            ..
        } = &r[3]
        else {
            panic!("{:?}", r[3]);
        };
        assert!(!accepted);
        assert_eq!(error.as_deref(), Some("policy failed: NaN"));
        assert_eq!(actions[0][1..], [None; 4]);
        assert_eq!(
            r[4],
            Record::Hold {
                t: 10.2,
                reason: "audio stale for 210 ms".into()
            }
        );
        assert!(matches!(&r[5], Record::Frame(f) if f.seq == 3 && f.frame_t == 10.25));
        assert_eq!(
            r[6],
            Record::Onset {
                t: 10.254,
                frame_t: 10.25,
                seq: 3,
                strength: Some(6.5)
            }
        );
        assert_eq!(r[7], Record::Skipped { t: 10.26, ticks: 4 });
        assert_eq!(
            r[8],
            Record::NotReady {
                t: 10.27,
                missing: "no point cloud yet".into()
            }
        );
        assert_eq!(r[9], Record::ReAnchor { t: 10.28 });
        assert_eq!(r[10], Record::AudioRestart { t: 10.29 });
        assert!(
            matches!(&r[11], Record::Status { rate_hz: None, ages_ms, .. } if ages_ms[1].is_none())
        );
        assert!(matches!(
            &r[12],
            Record::Setpoint {
                measured: None,
                hold: Some(_),
                ..
            }
        ));
        assert_eq!(r[13], Record::Resume { t: 10.4 });
        assert!(matches!(&r[14], Record::End { t, error: None, .. } if *t == 10.5));
    }

    #[test]
    fn a_malformed_line_is_an_error_with_its_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.jsonl");
        let good = r#"{"type":"resume","t":1.0}"#;
        for (bad, column) in [
            (r#"{"type":"hold","t":1.1}"#, None),
            (r#"{"type":"hold","t":"soon","reason":"x"}"#, None),
            (r#"{"t":1.1}"#, Some(9)),
            ("[1, 2]", Some(2)),
            ("{\"type\":\"hold\",", Some(15)),
            ("garbage", Some(1)),
        ] {
            std::fs::write(&path, format!("{good}\n\n{bad}\n{good}\n")).unwrap();
            match read(&path) {
                Err(LogError::Malformed {
                    line,
                    column: c,
                    message,
                    ..
                }) => {
                    assert_eq!((line, c), (3, column), "{bad}: {message}");
                    assert!(!message.contains("line 1"), "{message}");
                }
                other => panic!("{bad}: {other:?}"),
            }
        }
        // A renamed field reads as a missing one, not as an empty series.
        std::fs::write(&path, r#"{"type":"hold","t":1.1,"why":"stop"}"#).unwrap();
        let e = read(&path).unwrap_err();
        assert!(
            e.to_string().ends_with("line 1: missing field `reason`"),
            "{e}"
        );
        let missing = read(&dir.path().join("none.jsonl")).unwrap_err();
        assert!(matches!(missing, LogError::Io { .. }), "{missing:?}");
    }

    #[test]
    fn a_last_line_cut_off_is_left_out_and_reported() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.jsonl");
        let good = r#"{"type":"resume","t":1.0}"#;
        std::fs::write(
            &path,
            format!("{good}\n{good}\n{{\"type\":\"hold\",\"t\":1."),
        )
        .unwrap();
        let contents = read(&path).unwrap();
        assert_eq!(contents.records.len(), 2);
        assert_eq!(contents.cut_off, Some(3));
        // The same line finished by a newline was written whole: it is malformed.
        std::fs::write(&path, format!("{good}\n{{\"type\":\"hold\",\"t\":1.\n")).unwrap();
        assert!(matches!(
            read(&path),
            Err(LogError::Malformed { line: 2, .. })
        ));
    }

    #[test]
    fn a_lost_frame_is_silence_and_later_frames_keep_their_time() {
        let line = |seq: u32, frame_t: f64| FrameLine {
            t: frame_t + 0.003,
            frame_t,
            seq,
            mel: vec![9; 4],
        };
        // Seq 3 lost; then the edge restarts (seq back to 0) 50 ms later.
        let frames = [line(1, 2.00), line(2, 2.01), line(4, 2.03), line(0, 2.08)];
        let (t0, grid) = frame_grid(&frames, |f| f.frame_t - 1.0);
        assert!((t0 - 1.00).abs() < 1e-9, "{t0}");
        assert_eq!(grid.len(), 9);
        assert_eq!(grid[2], vec![0; 4]);
        assert_eq!(grid[3], vec![9; 4]);
        assert_eq!(grid[8], vec![9; 4]);
        assert!(grid[4..8].iter().all(|f| f == &vec![0; 4]));
    }

    #[test]
    fn a_burst_of_late_stamped_frames_does_not_move_the_grid() {
        // Frame k is at 1.0 + 10 ms · k, but the first ten arrive in a burst stamped late.
        let frames: Vec<FrameLine> = (0..40u32)
            .map(|k| {
                let on_time = 1.0 + f64::from(k) * 0.01;
                let frame_t = if k < 10 {
                    1.05 + f64::from(k) * 0.005
                } else {
                    on_time
                };
                FrameLine {
                    t: frame_t,
                    frame_t,
                    seq: k,
                    mel: vec![1; 4],
                }
            })
            .collect();
        let (t0, grid) = frame_grid(&frames, |f| f.frame_t);
        assert_eq!(grid.len(), 40);
        assert!((t0 - 1.0).abs() < 1e-9, "{t0}");
    }
}
