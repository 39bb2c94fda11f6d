//! The run log: JSON lines, one object per line, each with a `"type"` and the host time `"t"`
//! (s). `avp run --plot LOG --out DIR` draws it, the bench reads it back ([`read`]); any
//! JSON-lines reader can too.
//!
//! | type | when | fields |
//! |---|---|---|
//! | `start` | once | `config`, `audio`, `point_cloud`, `nuc`, `policy`, `stream_rate_hz` |
//! | `chunk` | each inference | `id`, `t_obs`, `latency_s`, `late`, `accepted`, `dropped_stale`, `error`, `actions` (`[t, x, y, z, closure]` per executed action) |
//! | `setpoint` | every `log.setpoint_every`-th setpoint | `p` (m), `q` (x, y, z, w), `g`, `v` (m/s), `mode`, `measured` (m, or null), `hold` (reason or null) |
//! | `onset` | a frame with an onset flag arrives (`t`: its arrival) | `frame_t` (its host time from the edge clock mapping), `seq`, `strength` |
//! | `frame` | every wire frame as it arrives (`t`: its arrival), only with `log.frames = true` (100 a second) | `frame_t` (as for `onset`), `seq`, `mel` (the 64 quantised log-Mel codes as on the wire) |
//! | `hold` / `resume` | hold starts / clears | `reason` |
//! | `skipped` | ticks passed during an inference | `ticks` |
//! | `not_ready` | an observation could not be built | `missing` |
//! | `re_anchor` | the NUC refused to resume; plan restarted at the measured pose | |
//! | `status` | every second | `rate_hz`, `latency_ms`, `ages_ms` (audio, point cloud, robot), `hold` |
//! | `end` | once | `stats` (the controller's and the smoother's counters) |

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use serde::Deserialize;
use serde_json::{json, Value};

use super::controller::{ChunkOutcome, Event};
use crate::motion::{Seconds, Setpoint};

/// A run log being written.
pub struct RunLog {
    out: BufWriter<File>,
}

fn round(v: f64, digits: i32) -> f64 {
    let k = 10f64.powi(digits);
    (v * k).round() / k
}

impl RunLog {
    /// Creates (or truncates) the file.
    pub fn create(path: &Path) -> std::io::Result<Self> {
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)?;
        }
        Ok(Self {
            out: BufWriter::new(File::create(path)?),
        })
    }

    /// Writes one record.
    pub fn write(&mut self, kind: &str, t: Seconds, mut fields: Value) {
        if let Some(map) = fields.as_object_mut() {
            map.insert("type".into(), json!(kind));
            map.insert("t".into(), json!(round(t.0, 6)));
        }
        // A full disk must not stop the robot: the log is best effort.
        let _ = serde_json::to_writer(&mut self.out, &fields);
        let _ = self.out.write_all(b"\n");
    }

    /// Writes a controller event.
    pub fn event(&mut self, event: &Event) {
        match event {
            Event::Chunk(o) => self.chunk(o),
            Event::Hold { t, reason } => {
                self.write("hold", *t, json!({"reason": reason.to_string()}))
            }
            Event::Resume { t } => self.write("resume", *t, json!({})),
            Event::SkippedTicks { t, ticks } => self.write("skipped", *t, json!({"ticks": ticks})),
            Event::NotReady { t, missing } => {
                self.write("not_ready", *t, json!({"missing": missing.to_string()}))
            }
            Event::ReAnchored { t } => self.write("re_anchor", *t, json!({})),
            Event::AudioRestarted { t } => self.write("audio_restart", *t, json!({})),
        }
    }

    fn chunk(&mut self, o: &ChunkOutcome) {
        let actions: Vec<Value> = o
            .actions
            .actions
            .iter()
            .map(|a| {
                json!([
                    round(a.t.0, 6),
                    a.action[0],
                    a.action[1],
                    a.action[2],
                    a.action[9]
                ])
            })
            .collect();
        let (accepted, dropped, error) = match &o.result {
            Ok(r) => (true, r.dropped_stale, Value::Null),
            Err(e) => (false, 0, json!(e.to_string())),
        };
        self.write(
            "chunk",
            o.t_obs + o.latency,
            json!({
                "id": o.id,
                "t_obs": round(o.t_obs.0, 6),
                "latency_s": round(o.latency.0, 6),
                "late": o.late,
                "accepted": accepted,
                "dropped_stale": dropped,
                "error": error,
                "actions": actions,
            }),
        );
    }

    /// Writes the arrival of an onset frame (end-to-end latency is measured from these).
    pub fn onset(&mut self, arrived: Seconds, f: &crate::edge_link::TimedFrame) {
        self.write(
            "onset",
            arrived,
            json!({
                "frame_t": round(f.t_host_us as f64 * 1e-6, 6),
                "seq": f.frame.seq,
                "strength": round(f64::from(f.frame.onset_strength), 3),
            }),
        );
    }

    /// Writes a wire frame as it arrived (`log.frames = true`): what the policy heard.
    pub fn frame(&mut self, arrived: Seconds, f: &crate::edge_link::TimedFrame) {
        self.write(
            "frame",
            arrived,
            json!({
                "frame_t": round(f.t_host_us as f64 * 1e-6, 6),
                "seq": f.frame.seq,
                "mel": f.frame.mel_q.as_slice(),
            }),
        );
    }

    /// Writes a setpoint with the measured position and the hold reason.
    pub fn setpoint(&mut self, sp: &Setpoint, measured: Option<[f64; 3]>, hold: Option<String>) {
        let p = sp.pose.position;
        let q = sp.pose.orientation.coords;
        let v = sp.velocity.linear;
        self.write(
            "setpoint",
            sp.t,
            json!({
                "p": [round(p.x, 6), round(p.y, 6), round(p.z, 6)],
                "q": [round(q.x, 6), round(q.y, 6), round(q.z, 6), round(q.w, 6)],
                "g": round(sp.pose.closure, 5),
                "v": [round(v.x, 5), round(v.y, 5), round(v.z, 5)],
                "mode": format!("{:?}", sp.mode),
                "measured": measured.map(|m| m.map(|x| round(x, 6))),
                "hold": hold,
            }),
        );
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

/// A record of a run log read back: the types and fields that [`crate::run::plot`] and the
/// bench use (the rest of a line is ignored; other types are [`Record::Other`]).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Record {
    /// The run started (`t`: host time).
    Start { t: f64 },
    /// An inference's outcome, at its answer's arrival `t`.
    Chunk {
        t: f64,
        t_obs: f64,
        latency_s: f64,
        late: bool,
        accepted: bool,
        /// Why it was refused.
        error: Option<String>,
    },
    /// A setpoint: position (m), orientation (x, y, z, w), closure, measured position.
    Setpoint {
        t: f64,
        p: [f64; 3],
        q: [f64; 4],
        g: f64,
        measured: Option<[f64; 3]>,
    },
    /// An onset frame arrived at `t`; `frame_t` is its host time from the edge clock mapping.
    Onset { t: f64, frame_t: f64 },
    /// A wire frame.
    Frame(FrameLine),
    /// A hold starts.
    Hold { t: f64, reason: String },
    /// A hold clears.
    Resume { t: f64 },
    /// The run ended.
    End { t: f64 },
    /// Any other type.
    #[serde(other)]
    Other,
}

impl Record {
    /// The record's host time (None for [`Record::Other`]).
    pub fn t(&self) -> Option<f64> {
        match self {
            Record::Start { t }
            | Record::Chunk { t, .. }
            | Record::Setpoint { t, .. }
            | Record::Onset { t, .. }
            | Record::Frame(FrameLine { t, .. })
            | Record::Hold { t, .. }
            | Record::Resume { t }
            | Record::End { t } => Some(*t),
            Record::Other => None,
        }
    }
}

/// A `frame` record.
#[derive(Debug, Clone, PartialEq, Deserialize)]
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

/// Reads a run log. Lines that are not a record (a line cut off when the run was killed) are
/// skipped: a log is best effort, and what it has is still worth reading.
pub fn read(path: &Path) -> std::io::Result<Vec<Record>> {
    let text = std::fs::read_to_string(path)?;
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect())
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
mod tests {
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

    #[test]
    fn frames_holds_and_chunks_parse_back() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.jsonl");
        let mut log = RunLog::create(&path).unwrap();
        log.write("start", Seconds(1.0), json!({"config": "robot.toml"}));
        let mut f = frame(7, 1_234_567, 200);
        f.frame.mel_q[5] = 3;
        log.frame(Seconds(1.2355), &f);
        log.write(
            "hold",
            Seconds(1.3),
            json!({"reason": "audio stale for 210 ms"}),
        );
        log.write("status", Seconds(1.4), json!({"rate_hz": 1000.0}));
        log.write("resume", Seconds(1.5), json!({}));
        drop(log);
        let records = read(&path).unwrap();
        assert_eq!(records[0], Record::Start { t: 1.0 });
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
