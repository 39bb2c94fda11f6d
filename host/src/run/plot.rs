//! `avp run --plot LOG --out DIR`: the run log drawn as one SVG (`DIR/run.svg`), at the robot
//! where there is no simulator, on one time axis in seconds from the run's start: the log-Mel
//! spectrogram the host received (when the run logged its frames, `[log] frames = true`), the
//! commanded tilt of the tool from vertical, the commanded and measured position as a change
//! from where the run started (cm), the commanded closure, and every chunk's inference latency;
//! holds shaded red, refused chunks marked orange, late ones red.

use std::ops::Range;
use std::path::{Path, PathBuf};

use nalgebra::{Quaternion, UnitQuaternion};
use plotters::prelude::*;

use super::log::{frame_grid, read as read_log, LogError, Record};
use crate::figure::{
    draw_err, event_lines, legend, line, marker_legend, padded_range, spans, spectrogram_panel,
    time_chart, Area, Chart, DrawError, Marker, ORANGE,
};
use crate::motion::rotation::tilt_from_vertical;

/// Why the log could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The log could not be read, or a line of it is not a record.
    #[error(transparent)]
    Log(#[from] LogError),
    /// Writing the figure.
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
    /// Plotting failed.
    #[error("{path}: {error}")]
    Draw {
        /// The figure.
        path: PathBuf,
        /// Why.
        error: DrawError,
    },
}

/// What a run log holds, as series; times in seconds from the run's start.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Series {
    /// (t, commanded x, y, z, closure).
    pub commanded: Vec<(f64, [f64; 4])>,
    /// (t, commanded tilt of the tool from vertical, rad).
    pub tilt: Vec<(f64, f64)>,
    /// (t, measured x, y, z).
    pub measured: Vec<(f64, [f64; 3])>,
    /// (start, end) of each hold.
    pub holds: Vec<(f64, f64)>,
    /// (arrival, latency s, ok).
    pub chunks: Vec<(f64, f64, bool)>,
    /// Observation times of the refused chunks.
    pub refused: Vec<f64>,
    /// The wire frames on their 10 ms grid (codes, frame-major) and the time of the first.
    pub frames: Vec<u8>,
    pub frames_t0: f64,
}

/// Reads a run log.
pub fn read(path: &Path) -> Result<Series, PlotError> {
    let contents = read_log(path)?;
    if let Some(line) = contents.cut_off {
        tracing::warn!(
            "{}: line {line} cut off (the run was killed?): left out",
            path.display()
        );
    }
    let records = contents.records;
    let t0 = records.iter().find_map(Record::t).unwrap_or(0.0);
    let mut s = Series::default();
    let mut hold_since: Option<f64> = None;
    let mut last_t = 0.0;
    for r in &records {
        let t = r.t().map_or(last_t, |t| t - t0);
        last_t = t;
        match r {
            Record::Setpoint {
                p, q, g, measured, ..
            } => {
                s.commanded.push((t, [p[0], p[1], p[2], *g]));
                let q = UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2]));
                s.tilt.push((t, tilt_from_vertical(&q)));
                if let Some(m) = measured {
                    s.measured.push((t, *m));
                }
            }
            Record::Hold { .. } => hold_since = hold_since.or(Some(t)),
            Record::Resume { .. } | Record::End { .. } => {
                if let Some(a) = hold_since.take() {
                    s.holds.push((a, t));
                }
            }
            Record::Chunk {
                t_obs,
                latency_s,
                late,
                accepted,
                ..
            } => {
                s.chunks.push((t, *latency_s, *accepted && !late));
                if !accepted {
                    s.refused.push(t_obs - t0);
                }
            }
            _ => {}
        }
    }
    if let Some(a) = hold_since {
        s.holds.push((a, last_t));
    }
    let frames = records.iter().filter_map(|r| match r {
        Record::Frame(f) => Some(f),
        _ => None,
    });
    let (frames_t0, grid) = frame_grid(frames, |f| f.frame_t - t0);
    s.frames_t0 = frames_t0;
    s.frames = grid.concat();
    if s.commanded.is_empty() {
        return Err(PlotError::Empty(path.into()));
    }
    Ok(s)
}

/// Picture width and the heights of its panels (px).
const WIDTH: u32 = 1200;
const SPECTROGRAM_H: u32 = 320;
const PANEL_H: u32 = 190;

/// Draws `s` as an SVG at `path` (titled `title`).
pub fn draw(s: &Series, title: &str, path: &Path) -> Result<(), DrawError> {
    let t_end = s
        .commanded
        .iter()
        .map(|c| c.0)
        .chain(s.chunks.iter().map(|c| c.0))
        .fold(0.1, f64::max);
    let t = 0.0..t_end;
    let has_frames = !s.frames.is_empty();
    let height = 4 * PANEL_H + if has_frames { SPECTROGRAM_H } else { 0 } + 40;
    let root = SVGBackend::new(path, (WIDTH, height)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let root = root.titled(title, ("sans-serif", 18)).map_err(draw_err)?;
    let rest = if has_frames {
        let (top, rest) = root.split_vertically(SPECTROGRAM_H);
        let mut chart = spectrogram_panel(
            &top,
            "log-Mel the host received",
            &s.frames,
            s.frames_t0,
            t.clone(),
        )?;
        event_lines(&mut chart, &markers(s), 0.0..avp_edge::N_MELS as f64)?;
        rest
    } else {
        root
    };
    let panels = rest.split_evenly((4, 1));
    tilt_panel(&panels[0], s, t.clone())?;
    position_panel(&panels[1], s, t.clone())?;
    closure_panel(&panels[2], s, t.clone())?;
    latency_panel(&panels[3], s, t)?;
    rest.present().map_err(draw_err)
}

/// Refused chunks (orange).
fn refusals(s: &Series) -> Vec<Marker> {
    let refused = s.refused.iter().map(|&t| Marker {
        t,
        colour: ORANGE,
        name: "refused chunk",
    });
    refused.collect()
}

/// Hold starts (red) and refused chunks.
fn markers(s: &Series) -> Vec<Marker> {
    let holds = s.holds.iter().map(|h| Marker {
        t: h.0,
        colour: RED,
        name: "hold",
    });
    holds.chain(refusals(s)).collect()
}

/// Holds (shaded) and refusals (lines) behind a panel's lines.
fn backdrop(chart: &mut Chart, s: &Series, y: Range<f64>) -> Result<(), DrawError> {
    spans(chart, &s.holds, y.clone(), RED)?;
    event_lines(chart, &refusals(s), y)
}

fn tilt_panel(area: &Area, s: &Series, t: Range<f64>) -> Result<(), DrawError> {
    let deg: Vec<(f64, f64)> = s.tilt.iter().map(|&(t, a)| (t, a.to_degrees())).collect();
    let y = 0.0..deg.iter().map(|p| p.1).fold(10.0, f64::max) * 1.1;
    let mut chart = time_chart(area, None, t, y.clone(), "tilt from vertical (deg)", false)?;
    backdrop(&mut chart, s, y)?;
    line(&mut chart, deg, RED.stroke_width(2), "commanded tilt")?;
    marker_legend(&mut chart, &markers(s))?;
    legend(&mut chart)
}

fn position_panel(area: &Area, s: &Series, t: Range<f64>) -> Result<(), DrawError> {
    let start = s.commanded[0].1;
    let cm = |v: f64, axis: usize| (v - start[axis]) * 100.0;
    let commanded = |axis: usize| -> Vec<(f64, f64)> {
        s.commanded
            .iter()
            .map(|c| (c.0, cm(c.1[axis], axis)))
            .collect()
    };
    let measured = |axis: usize| -> Vec<(f64, f64)> {
        s.measured
            .iter()
            .map(|m| (m.0, cm(m.1[axis], axis)))
            .collect()
    };
    let all = (0..3).flat_map(|a| commanded(a).into_iter().chain(measured(a)));
    let y = padded_range(all.map(|p| p.1), 0.5, -1.0..1.0);
    let mut chart = time_chart(area, None, t, y.clone(), "position from start (cm)", false)?;
    backdrop(&mut chart, s, y)?;
    let colours = [BLUE, GREEN, MAGENTA];
    for (axis, name) in ["x", "y", "z"].iter().enumerate() {
        let c = colours[axis];
        line(&mut chart, commanded(axis), c.stroke_width(2), name)?;
        let label = format!("{name} measured");
        line(
            &mut chart,
            measured(axis),
            c.mix(0.4).stroke_width(1),
            &label,
        )?;
    }
    legend(&mut chart)
}

fn closure_panel(area: &Area, s: &Series, t: Range<f64>) -> Result<(), DrawError> {
    let y = -0.05..1.05;
    let mut chart = time_chart(area, None, t, y.clone(), "closure (0 open … 1 shut)", false)?;
    backdrop(&mut chart, s, y)?;
    let pts = s.commanded.iter().map(|c| (c.0, c.1[3])).collect();
    line(&mut chart, pts, BLACK.stroke_width(2), "commanded closure")?;
    legend(&mut chart)
}

fn latency_panel(area: &Area, s: &Series, t: Range<f64>) -> Result<(), DrawError> {
    let hi = s.chunks.iter().map(|c| c.1 * 1e3).fold(1.0, f64::max) * 1.15;
    let y = 0.0..hi;
    let mut chart = time_chart(area, None, t, y.clone(), "inference latency (ms)", true)?;
    backdrop(&mut chart, s, y)?;
    for (ok, colour, label) in [(true, BLUE, "chunk"), (false, RED, "late or refused")] {
        let dots = s
            .chunks
            .iter()
            .filter(move |c| c.2 == ok)
            .map(move |c| Circle::new((c.0, c.1 * 1e3), 3, colour.filled()));
        chart
            .draw_series(dots)
            .map_err(draw_err)?
            .label(label)
            .legend(move |(x, y)| Circle::new((x + 7, y), 3, colour.filled()));
    }
    legend(&mut chart)
}

/// Reads `log` and writes `out/run.svg`; returns its path.
pub fn plot(log: &Path, out: &Path) -> Result<PathBuf, PlotError> {
    let series = read(log)?;
    std::fs::create_dir_all(out).map_err(|e| PlotError::Io {
        path: out.into(),
        message: e.to_string(),
    })?;
    let file = out.join("run.svg");
    let title = format!(
        "{} — {:.1} s, {} chunks, {} holds",
        log.display(),
        series.commanded.last().map_or(0.0, |c| c.0),
        series.chunks.len(),
        series.holds.len()
    );
    draw(&series, &title, &file).map_err(|error| PlotError::Draw {
        path: file.clone(),
        error,
    })?;
    Ok(file)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame_line(t: f64, seq: u32) -> String {
        let mel = [120u8; avp_edge::N_MELS];
        let mel = mel.map(|c| c.to_string()).join(",");
        format!(
            r#"{{"type":"frame","t":{},"frame_t":{t},"seq":{seq},"mel":[{mel}]}}"#,
            t + 0.004
        )
    }

    #[test]
    fn a_log_becomes_series_and_svg() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("run.jsonl");
        // Tool pointing down (180° about x), then tilted a further 30° about y.
        let down = r#""q":[1,0,0,0]"#;
        let tilted = r#""q":[0.965926,0,0.258819,0]"#;
        let mut lines = vec![
            r#"{"type":"start","t":10.0,"config":"robot.toml","audio":"edge","point_cloud":"replay","nuc":"172.16.0.2:47800","policy":null,"stream_rate_hz":1000.0}"#.to_string(),
            format!(r#"{{"type":"setpoint","t":10.1,"p":[0.5,0,0.3],{down},"g":0.0,"v":[0,0,0],"mode":"Holding","measured":[0.5,0,0.3],"hold":null}}"#),
            r#"{"type":"chunk","t":10.15,"id":1,"t_obs":10.1,"latency_s":0.05,"late":false,"accepted":true,"dropped_stale":0,"error":null,"actions":[[10.2,0.5,0,0.3,0]]}"#.into(),
            r#"{"type":"chunk","t":10.18,"id":2,"t_obs":10.12,"latency_s":0.06,"late":false,"accepted":false,"dropped_stale":0,"error":"action 3: not finite","actions":[[10.22,null,0,0.3,0]]}"#.into(),
            r#"{"type":"hold","t":10.2,"reason":"audio stale for 210 ms"}"#.into(),
            format!(r#"{{"type":"setpoint","t":10.3,"p":[0.51,0,0.3],{tilted},"g":0.1,"v":[0,0,0],"mode":"Tracking","measured":null,"hold":"audio stale for 210 ms"}}"#),
        ];
        lines.extend((0..30).map(|k| frame_line(10.0 + k as f64 * 0.01, k)));
        lines.push(r#"{"type":"end","t":10.4,"stats":"","smoother":"","error":null}"#.into());
        std::fs::write(&log, lines.join("\n")).unwrap();
        let s = read(&log).unwrap();
        let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
        assert_eq!(s.commanded.len(), 2);
        assert!(close(s.commanded[0].0, 0.1), "times from the start");
        assert_eq!(s.measured.len(), 1);
        assert!(s.tilt[0].1.abs() < 1e-6, "pointing down is upright");
        assert!(
            (s.tilt[1].1.to_degrees() - 30.0).abs() < 1e-3,
            "{:?}",
            s.tilt
        );
        assert_eq!(s.holds.len(), 1);
        assert!(close(s.holds[0].0, 0.2) && close(s.holds[0].1, 0.4));
        assert_eq!(s.chunks.len(), 2);
        assert!(s.chunks[0].2 && !s.chunks[1].2);
        assert_eq!(s.refused.len(), 1);
        assert!(close(s.refused[0], 0.12));
        assert_eq!(s.frames.len(), 30 * avp_edge::N_MELS);
        assert!(close(s.frames_t0, 0.0));
        let file = plot(&log, &dir.path().join("fig")).unwrap();
        let text = std::fs::read_to_string(file).unwrap();
        assert!(text.starts_with("<svg"), "an SVG");
        for label in [
            "time (s)",
            "tilt from vertical (deg)",
            "position from start (cm)",
            "mel band (centre Hz)",
            "inference latency (ms)",
        ] {
            assert!(text.contains(label), "labelled {label}");
        }
    }

    #[test]
    fn without_frames_there_is_no_spectrogram() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("run.jsonl");
        let line = r#"{"type":"setpoint","t":1.0,"p":[0.5,0,0.3],"q":[1,0,0,0],"g":0.0,"v":[0,0,0],"mode":"Holding","measured":null,"hold":null}"#;
        std::fs::write(&log, line).unwrap();
        let file = plot(&log, dir.path()).unwrap();
        let text = std::fs::read_to_string(file).unwrap();
        assert!(!text.contains("mel band") && text.contains("tilt from vertical"));
    }

    #[test]
    fn a_log_without_setpoints_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("run.jsonl");
        std::fs::write(&log, r#"{"type":"resume","t":1.0}"#).unwrap();
        assert!(matches!(read(&log), Err(PlotError::Empty(_))));
    }

    #[test]
    fn a_log_from_the_writer_is_drawn() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("run.jsonl");
        super::super::log::tests::write_every_kind(&log);
        let s = read(&log).unwrap();
        let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
        assert_eq!(s.commanded.len(), 2);
        assert!(close(s.commanded[0].0, 0.1) && close(s.commanded[1].1[0], 0.51));
        assert!(s.tilt[0].1.abs() < 1e-6, "pointing down is upright");
        assert_eq!(s.measured.len(), 1);
        assert_eq!(s.holds.len(), 1);
        assert!(close(s.holds[0].0, 0.2) && close(s.holds[0].1, 0.4));
        assert_eq!(s.chunks.len(), 2);
        assert!(s.chunks[0].2 && !s.chunks[1].2);
        assert!(close(s.chunks[0].1, 0.05));
        assert_eq!(s.refused.len(), 1);
        assert!(close(s.refused[0], 0.12));
        assert_eq!(s.frames.len(), avp_edge::N_MELS);
        assert!(plot(&log, &dir.path().join("fig")).is_ok());
    }

    #[test]
    fn a_malformed_log_is_refused_with_its_line() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("run.jsonl");
        let line = r#"{"type":"setpoint","t":1.0,"p":[0.5,0,0.3],"q":[1,0,0,0],"g":0.0,"v":[0,0,0],"mode":"Holding","measured":null,"hold":null}"#;
        std::fs::write(
            &log,
            format!("{line}\n{}\n", line.replace("\"p\"", "\"position\"")),
        )
        .unwrap();
        let e = read(&log).unwrap_err();
        assert!(
            matches!(e, PlotError::Log(LogError::Malformed { line: 2, .. })),
            "{e}"
        );
        assert!(e.to_string().contains("missing field `p`"), "{e}");
    }
}
