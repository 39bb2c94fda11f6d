//! `avp run --plot LOG --out DIR`: the run log drawn as one SVG (hand-written, no plotting
//! library): commanded and measured x, y, z and closure over time with the hold intervals
//! shaded, and the latency of every chunk against the budget, late or refused ones in red.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde_json::Value;

/// Why the log could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// Reading the log or writing the figure.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        message: String,
    },
    /// The log has nothing to draw.
    #[error("{0}: no setpoint records (was log.setpoint_every set?)")]
    Empty(PathBuf),
}

/// What a run log holds, as series.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Series {
    /// (t, commanded x, y, z, closure).
    pub commanded: Vec<(f64, [f64; 4])>,
    /// (t, measured x, y, z).
    pub measured: Vec<(f64, [f64; 3])>,
    /// (start, end) of each hold.
    pub holds: Vec<(f64, f64)>,
    /// (arrival, latency s, ok).
    pub chunks: Vec<(f64, f64, bool)>,
}

/// Reads a run log.
pub fn read(path: &Path) -> Result<Series, PlotError> {
    let text = std::fs::read_to_string(path).map_err(|e| PlotError::Io {
        path: path.into(),
        message: e.to_string(),
    })?;
    let mut s = Series::default();
    let mut hold_since: Option<f64> = None;
    let mut last_t = 0.0;
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<Value>(line) else {
            continue;
        };
        let t = v["t"].as_f64().unwrap_or(last_t);
        last_t = t;
        let f = |x: &Value| x.as_f64().unwrap_or(f64::NAN);
        match v["type"].as_str().unwrap_or("") {
            "setpoint" => {
                let p = &v["p"];
                s.commanded
                    .push((t, [f(&p[0]), f(&p[1]), f(&p[2]), f(&v["g"])]));
                if let Some(m) = v["measured"].as_array() {
                    s.measured.push((t, [f(&m[0]), f(&m[1]), f(&m[2])]));
                }
            }
            "hold" => hold_since = hold_since.or(Some(t)),
            "resume" | "end" => {
                if let Some(a) = hold_since.take() {
                    s.holds.push((a, t));
                }
            }
            "chunk" => {
                let ok = v["accepted"].as_bool().unwrap_or(false)
                    && !v["late"].as_bool().unwrap_or(false);
                s.chunks.push((t, f(&v["latency_s"]), ok));
            }
            _ => {}
        }
    }
    if let Some(a) = hold_since {
        s.holds.push((a, last_t));
    }
    if s.commanded.is_empty() {
        return Err(PlotError::Empty(path.into()));
    }
    Ok(s)
}

const W: f64 = 900.0;
const PANEL_H: f64 = 150.0;
const LEFT: f64 = 60.0;
const COLOURS: [&str; 4] = ["#1f77b4", "#2ca02c", "#d62728", "#9467bd"];

struct Panel {
    top: f64,
    t: (f64, f64),
    y: (f64, f64),
}

impl Panel {
    fn x(&self, t: f64) -> f64 {
        LEFT + (t - self.t.0) / (self.t.1 - self.t.0).max(1e-9) * (W - LEFT - 20.0)
    }
    fn y(&self, v: f64) -> f64 {
        self.top + PANEL_H - (v - self.y.0) / (self.y.1 - self.y.0).max(1e-9) * PANEL_H
    }
}

fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-3);
    (lo - pad, hi + pad)
}

fn polyline(
    svg: &mut String,
    p: &Panel,
    pts: impl Iterator<Item = (f64, f64)>,
    colour: &str,
    dash: bool,
) {
    let mut d = String::new();
    for (t, v) in pts.filter(|(_, v)| v.is_finite()) {
        let _ = write!(d, "{:.1},{:.1} ", p.x(t), p.y(v));
    }
    let dash = if dash {
        " stroke-dasharray=\"4 3\""
    } else {
        ""
    };
    let _ = writeln!(
        svg,
        "<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"1.2\"{dash} points=\"{d}\"/>"
    );
}

fn frame(svg: &mut String, p: &Panel, title: &str, holds: &[(f64, f64)]) {
    for &(a, b) in holds {
        let _ = writeln!(
            svg,
            "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{PANEL_H}\" fill=\"#fdd\"/>",
            p.x(a),
            p.top,
            (p.x(b) - p.x(a)).max(1.0)
        );
    }
    let _ = writeln!(svg, "<rect x=\"{LEFT}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{PANEL_H}\" fill=\"none\" stroke=\"#888\"/>", p.top, W - LEFT - 20.0);
    let _ = writeln!(
        svg,
        "<text x=\"{LEFT}\" y=\"{:.1}\" font-size=\"12\">{title}</text>",
        p.top - 4.0
    );
    for v in [p.y.0, p.y.1] {
        let _ = writeln!(
            svg,
            "<text x=\"4\" y=\"{:.1}\" font-size=\"10\">{v:.3}</text>",
            p.y(v) + 4.0
        );
    }
}

/// Draws `series` as SVG text.
pub fn svg(s: &Series) -> String {
    let t = range(
        s.commanded
            .iter()
            .map(|c| c.0)
            .chain(s.chunks.iter().map(|c| c.0)),
    );
    let mut svg = String::new();
    let height = 5.0 * (PANEL_H + 30.0) + 30.0;
    let _ = writeln!(svg, "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{W}\" height=\"{height}\" font-family=\"sans-serif\">");
    let names = ["x (m)", "y (m)", "z (m)", "closure"];
    for (axis, name) in names.iter().enumerate() {
        let values = s.commanded.iter().map(|c| c.1[axis]).chain(
            s.measured
                .iter()
                .filter(|_| axis < 3)
                .map(|m| m.1[axis.min(2)]),
        );
        let p = Panel {
            top: 30.0 + axis as f64 * (PANEL_H + 30.0),
            t,
            y: range(values),
        };
        frame(
            &mut svg,
            &p,
            &format!("{name}: commanded (solid), measured (dashed); holds shaded"),
            &s.holds,
        );
        polyline(
            &mut svg,
            &p,
            s.commanded.iter().map(|c| (c.0, c.1[axis])),
            COLOURS[axis],
            false,
        );
        if axis < 3 {
            polyline(
                &mut svg,
                &p,
                s.measured.iter().map(|m| (m.0, m.1[axis])),
                "#555",
                true,
            );
        }
    }
    let p = Panel {
        top: 30.0 + 4.0 * (PANEL_H + 30.0),
        t,
        y: range(s.chunks.iter().map(|c| c.1 * 1e3).chain([0.0])),
    };
    frame(
        &mut svg,
        &p,
        "inference latency (ms) per chunk; red: late or refused",
        &s.holds,
    );
    for &(at, lat, ok) in &s.chunks {
        let colour = if ok { "#1f77b4" } else { "#d62728" };
        let _ = writeln!(
            svg,
            "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"2.5\" fill=\"{colour}\"/>",
            p.x(at),
            p.y(lat * 1e3)
        );
    }
    svg.push_str("</svg>\n");
    svg
}

/// Reads `log` and writes `out/run.svg`; returns its path.
pub fn plot(log: &Path, out: &Path) -> Result<PathBuf, PlotError> {
    let series = read(log)?;
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |e: std::io::Error| PlotError::Io {
            path,
            message: e.to_string(),
        }
    };
    std::fs::create_dir_all(out).map_err(io(out))?;
    let file = out.join("run.svg");
    std::fs::write(&file, svg(&series)).map_err(io(&file))?;
    Ok(file)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_log_becomes_series_and_svg() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("run.jsonl");
        let lines = [
            r#"{"type":"start","t":0.0}"#,
            r#"{"type":"setpoint","t":0.1,"p":[0.5,0,0.3],"g":0.0,"measured":[0.5,0,0.3]}"#,
            r#"{"type":"chunk","t":0.15,"latency_s":0.05,"late":false,"accepted":true}"#,
            r#"{"type":"hold","t":0.2,"reason":"audio stale for 210 ms"}"#,
            r#"{"type":"setpoint","t":0.3,"p":[0.51,0,0.3],"g":0.1,"measured":null}"#,
            r#"{"type":"end","t":0.4}"#,
        ];
        std::fs::write(&log, lines.join("\n")).unwrap();
        let s = read(&log).unwrap();
        assert_eq!(s.commanded.len(), 2);
        assert_eq!(s.measured.len(), 1);
        assert_eq!(s.holds, vec![(0.2, 0.4)]);
        assert_eq!(s.chunks, vec![(0.15, 0.05, true)]);
        let file = plot(&log, &dir.path().join("fig")).unwrap();
        let text = std::fs::read_to_string(file).unwrap();
        assert!(text.starts_with("<svg") && text.contains("polyline"));
    }
}
