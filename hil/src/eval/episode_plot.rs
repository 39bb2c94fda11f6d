//! The picture of one closed-loop episode (`avp-hil eval --plot DIR`), on one time axis in
//! seconds: the log-Mel spectrogram the host received (the resonance rising as the cup fills),
//! the commanded and measured tilt, and the decisive state — the air column against the
//! expert's target for that seed, or the door angle with the latch's click — with markers
//! where pouring started and stopped, where the robot was held and where chunks were refused.
//! The drawing pieces are the host's ([`avp_host::figure`]), shared with `avp run --plot`.

use std::path::Path;

use avp_host::figure::{
    event_lines, legend, line, marker_legend, spectrogram_panel, time_chart, Area, DrawError,
    Marker, ORANGE,
};
use plotters::prelude::*;

use crate::data::render::draw_err;
use crate::error::HilError;
use crate::eval::episode_trace::{EpisodeTrace, TraceStep};
use crate::eval::score::Verdict;
use crate::sim::task::TaskKind;

/// Draws `trace` (judged by `verdict`) as an SVG at `path`.
pub fn draw(trace: &EpisodeTrace, verdict: &Verdict, path: &Path) -> Result<(), HilError> {
    let t_end = trace.steps.last().map_or(1.0, |s| s.t_s).max(1.0);
    let t_range = 0.0..t_end;
    let root = SVGBackend::new(path, (1200, 900)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let [spec_area, tilt_area, state_area] = {
        let (a, rest) = root.split_vertically(380);
        let (b, c) = rest.split_vertically(240);
        [a, b, c]
    };
    let mut spec = spectrogram_panel(
        &spec_area,
        &format!("{}: log-Mel the host received", title(trace, verdict)),
        &trace.frames.concat(),
        trace.frames_t0_s,
        t_range.clone(),
    )?;
    event_lines(&mut spec, &markers(trace), 0.0..avp_edge::N_MELS as f64)?;
    tilt_panel(&tilt_area, trace, t_range.clone())?;
    state_panel(&state_area, trace, t_range)?;
    root.present().map_err(draw_err)
}

/// "pour ii seed 7 — score 0.93 (success)".
fn title(trace: &EpisodeTrace, verdict: &Verdict) -> String {
    format!(
        "{} {} seed {} — score {:.2}{}{}",
        trace.task,
        trace.container,
        trace.seed,
        verdict.score(),
        if verdict.failed() {
            " (failed"
        } else {
            " (success"
        },
        if verdict.timed_out {
            ", timed out)"
        } else {
            ")"
        },
    )
}

/// Event markers: pour start (green) and stop (black), latch click (green), holds (red),
/// refused chunks (orange).
fn markers(trace: &EpisodeTrace) -> Vec<Marker> {
    let at = |t: f64, colour: RGBColor, name: &'static str| Marker { t, colour, name };
    let mut m = Vec::new();
    if let Some((a, b)) = trace.pour_span() {
        m.push(at(a, GREEN, "pouring starts"));
        m.push(at(b, BLACK, "pouring stops"));
    }
    if let Some(t) = trace.latch_time() {
        m.push(at(t, GREEN, "latch clicks"));
    }
    m.extend(trace.holds.iter().map(|h| at(h.0, RED, "hold")));
    m.extend(
        trace
            .refused
            .iter()
            .map(|r| at(r.0, ORANGE, "refused chunk")),
    );
    m
}

/// The steps' `f` against time, converted by `scale`.
fn series(trace: &EpisodeTrace, f: fn(&TraceStep) -> f64, scale: f64) -> Vec<(f64, f64)> {
    trace.steps.iter().map(|s| (s.t_s, f(s) * scale)).collect()
}

fn tilt_panel(
    area: &Area,
    trace: &EpisodeTrace,
    t_range: std::ops::Range<f64>,
) -> Result<(), DrawError> {
    let deg = 1f64.to_degrees();
    let commanded = series(trace, |s| s.tilt_commanded, deg);
    let measured = series(trace, |s| s.tilt_measured, deg);
    let hi = commanded
        .iter()
        .chain(&measured)
        .map(|p| p.1)
        .fold(10.0, f64::max)
        * 1.1;
    let mut chart = time_chart(area, None, t_range, 0.0..hi, "tilt (deg)", false)?;
    event_lines(&mut chart, &markers(trace), 0.0..hi)?;
    line(
        &mut chart,
        commanded,
        RED.mix(0.7).stroke_width(1),
        "commanded",
    )?;
    line(&mut chart, measured, BLUE.stroke_width(2), "measured")?;
    legend(&mut chart)
}

fn state_panel(
    area: &Area,
    trace: &EpisodeTrace,
    t_range: std::ops::Range<f64>,
) -> Result<(), DrawError> {
    let pour = trace.task == TaskKind::Pour.name();
    let (label, scale) = if pour {
        ("air column (cm)", 100.0)
    } else {
        ("door angle (deg)", 1f64.to_degrees())
    };
    let ys = series(trace, |s| s.decisive, scale);
    let goal = trace.expert_goal.map(|g| g * scale);
    let y_max = ys.iter().map(|p| p.1).chain(goal).fold(1.0, f64::max) * 1.1;
    let y_min = ys.iter().map(|p| p.1).fold(0.0, f64::min);
    let mut chart = time_chart(area, None, t_range.clone(), y_min..y_max, label, true)?;
    let marks = markers(trace);
    event_lines(&mut chart, &marks, y_min..y_max)?;
    marker_legend(&mut chart, &marks)?;
    let name = if pour { "air column" } else { "door" };
    line(&mut chart, ys, BLUE.stroke_width(2), name)?;
    if let Some(g) = goal {
        let target = vec![(t_range.start, g), (t_range.end, g)];
        line(
            &mut chart,
            target,
            BLACK.mix(0.6).stroke_width(1),
            "expert's target",
        )?;
    }
    legend(&mut chart)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::episode_trace::tests::trace;
    use crate::sim::container::ContainerId;
    use crate::sim::world::{EpisodeSpec, World};

    /// Draws a made-up episode of `task` (see [`trace`]) with frames all along and a hold.
    fn drawn(task: TaskKind, flow_or_latched: &[f64]) -> String {
        let mut trace = trace(task, flow_or_latched);
        trace.frames = vec![vec![100; avp_edge::N_MELS]; flow_or_latched.len() * 10];
        trace.holds.push((0.2, "audio stale for 201 ms".into()));
        let spec = EpisodeSpec {
            task,
            container: ContainerId::I,
            seed: trace.seed,
        };
        let verdict = Verdict::new(World::new(spec, 32).outcome(), false);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("episode.svg");
        draw(&trace, &verdict, &path).unwrap();
        std::fs::read_to_string(path).unwrap()
    }

    #[test]
    fn a_pour_is_drawn_against_the_experts_target_with_its_markers() {
        let svg = drawn(TaskKind::Pour, &[0.0, 0.0, 1e-5, 1e-5, 0.0]);
        for label in [
            "time (s)",
            "mel band (centre Hz)",
            "tilt (deg)",
            "air column (cm)",
            // (The SVG escapes the apostrophe.)
            "expert&apos;s target",
            "pouring starts",
            "pouring stops",
            "hold",
        ] {
            assert!(svg.contains(label), "labelled {label}");
        }
        assert!(!svg.contains("latch clicks"));
    }

    #[test]
    fn the_cabinet_is_drawn_with_the_door_and_the_latch_click() {
        let svg = drawn(TaskKind::Cabinet, &[1.0, 0.0, 0.0, 1.0, 1.0]);
        for label in ["door angle (deg)", "latch clicks", "time (s)"] {
            assert!(svg.contains(label), "labelled {label}");
        }
        assert!(!svg.contains("pouring starts") && !svg.contains("target"));
    }
}
