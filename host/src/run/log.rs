//! The run log: JSON lines, one object per line, each with a `"type"` and the host time `"t"`
//! (s). `avp run --plot LOG --out DIR` draws it; any JSON-lines reader can too.
//!
//! | type | when | fields |
//! |---|---|---|
//! | `start` | once | `config`, `audio`, `point_cloud`, `nuc`, `policy`, `stream_rate_hz` |
//! | `chunk` | each inference | `id`, `t_obs`, `latency_s`, `late`, `accepted`, `dropped_stale`, `error`, `actions` (`[t, x, y, z, closure]` per executed action) |
//! | `setpoint` | every `log.setpoint_every`-th setpoint | `p` (m), `q` (x, y, z, w), `g`, `v` (m/s), `mode`, `measured` (m, or null), `hold` (reason or null) |
//! | `onset` | a frame with an onset flag arrives (`t`: its arrival) | `frame_t` (its host time from the edge clock mapping), `seq`, `strength` |
//! | `hold` / `resume` | hold starts / clears | `reason` |
//! | `skipped` | ticks passed during an inference | `ticks` |
//! | `not_ready` | an observation could not be built | `missing` |
//! | `re_anchor` | the NUC refused to resume; plan restarted at the measured pose | |
//! | `status` | every second | `rate_hz`, `latency_ms`, `ages_ms` (audio, point cloud, robot), `hold` |
//! | `end` | once | `stats` (the controller's and the smoother's counters) |

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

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
                "g": round(sp.gripper, 5),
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
