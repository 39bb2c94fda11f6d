//! The picture of one closed-loop episode (`avp-hil eval --plot DIR`), on one time axis in
//! seconds: the log-Mel spectrogram the host received (the resonance rising as the cup fills),
//! the commanded and measured tilt, and the decisive state — the air column against the
//! expert's target for that seed, or the door angle with the latch's click — with markers
//! where pouring started and stopped, where the robot was held and where chunks were refused.

use std::path::Path;

use plotters::prelude::*;

use crate::episode_trace::EpisodeTrace;
use crate::error::HilError;
use crate::render::{draw_err, spectrogram_panel};
use crate::score::Verdict;
use crate::task::TaskKind;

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
    let title = format!(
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
    );
    let frames: Vec<u8> = trace.frames.concat();
    let mut spec = spectrogram_panel(
        &spec_area,
        &format!("{title}: log-Mel the host received"),
        &frames,
        trace.frames_t0_s,
        t_range.clone(),
    )?;
    let n_mels = avp_edge::N_MELS as f64;
    spec.draw_series(
        markers(trace).into_iter().map(|(t, colour)| {
            PathElement::new(vec![(t, 0.0), (t, n_mels)], colour.stroke_width(2))
        }),
    )
    .map_err(draw_err)?;
    tilt_panel(&tilt_area, trace, t_range.clone())?;
    state_panel(&state_area, trace, t_range)?;
    root.present().map_err(draw_err)
}

/// Event markers: pour start (green) and stop (black), latch click (green), holds (red),
/// refused chunks (orange).
fn markers(trace: &EpisodeTrace) -> Vec<(f64, RGBColor)> {
    let mut m = Vec::new();
    if let Some((a, b)) = trace.pour_span() {
        m.push((a, GREEN));
        m.push((b, BLACK));
    }
    if let Some(t) = trace.latch_time() {
        m.push((t, GREEN));
    }
    m.extend(trace.holds.iter().map(|h| (h.0, RED)));
    m.extend(trace.refused.iter().map(|r| (r.0, RGBColor(255, 140, 0))));
    m
}

fn tilt_panel(
    area: &DrawingArea<SVGBackend, plotters::coord::Shift>,
    trace: &EpisodeTrace,
    t_range: std::ops::Range<f64>,
) -> Result<(), HilError> {
    let deg = |r: f64| r.to_degrees();
    let hi = trace
        .steps
        .iter()
        .map(|s| deg(s.tilt_commanded.max(s.tilt_measured)))
        .fold(10.0, f64::max)
        * 1.1;
    let mut chart = ChartBuilder::on(area)
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(60)
        .build_cartesian_2d(t_range, 0.0..hi)
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .y_desc("tilt (deg)")
        .draw()
        .map_err(draw_err)?;
    let series = |f: fn(&crate::episode_trace::TraceStep) -> f64| {
        trace
            .steps
            .iter()
            .map(move |s| (s.t_s, f(s).to_degrees()))
            .collect::<Vec<_>>()
    };
    chart
        .draw_series(LineSeries::new(series(|s| s.tilt_commanded), RED.mix(0.7)))
        .map_err(draw_err)?
        .label("commanded")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], RED));
    chart
        .draw_series(LineSeries::new(
            series(|s| s.tilt_measured),
            BLUE.stroke_width(2),
        ))
        .map_err(draw_err)?
        .label("measured")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLUE));
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE)
        .draw()
        .map_err(draw_err)
}

fn state_panel(
    area: &DrawingArea<SVGBackend, plotters::coord::Shift>,
    trace: &EpisodeTrace,
    t_range: std::ops::Range<f64>,
) -> Result<(), HilError> {
    let pour = trace.task == TaskKind::Pour.name();
    let (label, scale) = if pour {
        ("air column (cm)", 100.0)
    } else {
        ("door angle (deg)", 180.0 / std::f64::consts::PI)
    };
    let ys: Vec<(f64, f64)> = trace
        .steps
        .iter()
        .map(|s| (s.t_s, s.decisive * scale))
        .collect();
    let y_max = ys.iter().map(|p| p.1).fold(1.0, f64::max) * 1.1;
    let y_min = ys.iter().map(|p| p.1).fold(0.0, f64::min);
    let mut chart = ChartBuilder::on(area)
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(t_range.clone(), y_min..y_max)
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc(label)
        .draw()
        .map_err(draw_err)?;
    chart
        .draw_series(LineSeries::new(ys, BLUE.stroke_width(2)))
        .map_err(draw_err)?
        .label(if pour { "air column" } else { "door" })
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLUE));
    if let Some(goal) = trace.expert_goal {
        let g = goal * scale;
        chart
            .draw_series(LineSeries::new(
                vec![(t_range.start, g), (t_range.end, g)],
                BLACK.mix(0.6),
            ))
            .map_err(draw_err)?
            .label("expert's target")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLACK));
    }
    chart
        .draw_series(
            markers(trace)
                .into_iter()
                .map(|(t, colour)| PathElement::new(vec![(t, y_min), (t, y_max)], colour)),
        )
        .map_err(draw_err)?;
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE)
        .draw()
        .map_err(draw_err)
}
