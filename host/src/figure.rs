//! Drawing helpers shared by `avp run --plot` ([`crate::run::plot`]) and the bench's pictures
//! (`avp-hil eval --plot`, `avp-hil render`): SVG through plotters, with no system font
//! libraries (plotters' naive text layout writes `<text>` elements). Charts put time in
//! seconds along x, so panels stacked on one picture share one time axis.

use std::ops::Range;

use avp_edge::quant::dequantise;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;

/// A plotting failure (plotters' own errors carry the backend's types; this keeps the message).
#[derive(Debug, thiserror::Error)]
#[error("drawing failed: {0}")]
pub struct DrawError(pub String);

/// Wraps a plotters error.
pub fn draw_err<E: std::fmt::Debug>(e: E) -> DrawError {
    DrawError(format!("{e:?}"))
}

/// A region of an SVG picture.
pub type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

/// A chart with time (s) along x and a value along y.
pub type Chart<'a> = ChartContext<'a, SVGBackend<'a>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Time between wire frames (s).
pub const HOP_S: f64 = avp_edge::HOP_US as f64 * 1e-6;
/// Most columns a spectrogram gets (frames are averaged beyond that, to keep files small).
const MAX_COLUMNS: usize = 600;
/// The spectrogram colours the loudest this many dB below the loudest cell; quieter is dark.
const DYNAMIC_RANGE_DB: f32 = 70.0;
/// Orange: refused chunks.
pub const ORANGE: RGBColor = RGBColor(255, 140, 0);

/// A viridis-like colour for `x` in [0, 1].
pub fn viridis(x: f64) -> RGBColor {
    const STOPS: [(f64, f64, f64); 5] = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let x = x.clamp(0.0, 1.0) * (STOPS.len() - 1) as f64;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f64;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    let mix = |p: f64, q: f64| (p + (q - p) * f).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

fn chart_on<'a>(
    area: &Area<'a>,
    caption: Option<&str>,
    t_range: Range<f64>,
    y_range: Range<f64>,
) -> Result<Chart<'a>, DrawError> {
    let mut builder = ChartBuilder::on(area);
    if let Some(c) = caption {
        builder.caption(c, ("sans-serif", 16));
    }
    builder
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(70)
        .build_cartesian_2d(t_range, y_range)
        .map_err(draw_err)
}

/// A line chart over `t_range` (s) × `y_range` with the y axis described by `y_desc` (name and
/// unit); the time axis is described too when `time_desc` (the bottom panel of a picture).
pub fn time_chart<'a>(
    area: &Area<'a>,
    caption: Option<&str>,
    t_range: Range<f64>,
    y_range: Range<f64>,
    y_desc: &str,
    time_desc: bool,
) -> Result<Chart<'a>, DrawError> {
    let mut chart = chart_on(area, caption, t_range, y_range)?;
    let mut mesh = chart.configure_mesh();
    mesh.y_desc(y_desc);
    if time_desc {
        mesh.x_desc("time (s)");
    }
    mesh.draw().map_err(draw_err)?;
    Ok(chart)
}

/// Draws wire frames (`frames_q`: quantised log-Mel, frame-major, [`HOP_S`] apart, the first
/// at `t0_s`) as a spectrogram on `area`: mel bands up the y axis (labelled by centre
/// frequency), time in seconds along x (frames outside `t_range` left out), the top
/// [`DYNAMIC_RANGE_DB`] in colour. Returns the chart for markers on top.
pub fn spectrogram_panel<'a>(
    area: &Area<'a>,
    caption: &str,
    frames_q: &[u8],
    t0_s: f64,
    t_range: Range<f64>,
) -> Result<Chart<'a>, DrawError> {
    let n_mels = avp_edge::N_MELS;
    let mut chart = chart_on(area, Some(caption), t_range.clone(), 0.0..n_mels as f64)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .y_desc("mel band (centre Hz)")
        .y_label_formatter(&|b| {
            format!(
                "{:.0}",
                avp_edge::mel_band_centre_hz((*b as usize).min(n_mels - 1))
            )
        })
        .draw()
        .map_err(draw_err)?;
    // Only the frames inside the time range are drawn (and count towards the colour scale).
    let first = ((t_range.start - t0_s) / HOP_S).floor().max(0.0) as usize;
    let last =
        (((t_range.end - t0_s) / HOP_S).ceil().max(0.0) as usize).min(frames_q.len() / n_mels);
    if first >= last {
        return Ok(chart);
    }
    let shown = &frames_q[first * n_mels..last * n_mels];
    let frames = last - first;
    let t_first = t0_s + first as f64 * HOP_S;
    let per = frames.div_ceil(MAX_COLUMNS).max(1);
    let db: Vec<f32> = shown.iter().map(|&q| dequantise(q)).collect();
    let hi = db.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let lo = hi - DYNAMIC_RANGE_DB;
    let mut cells = Vec::with_capacity(frames.div_ceil(per) * n_mels);
    for c in 0..frames.div_ceil(per) {
        let (f0, f1) = (c * per, ((c + 1) * per).min(frames));
        for k in 0..n_mels {
            let mean = (f0..f1).map(|f| db[f * n_mels + k]).sum::<f32>() / (f1 - f0) as f32;
            let colour = viridis(((mean - lo) / (hi - lo).max(1e-3)) as f64);
            let x0 = (t_first + f0 as f64 * HOP_S).max(t_range.start);
            let x1 = (t_first + f1 as f64 * HOP_S).min(t_range.end);
            cells.push(Rectangle::new(
                [(x0, k as f64), (x1, k as f64 + 1.0)],
                colour.filled(),
            ));
        }
    }
    chart.draw_series(cells).map_err(draw_err)?;
    Ok(chart)
}

/// An event in time, drawn as a vertical line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Marker {
    /// When (s).
    pub t: f64,
    pub colour: RGBColor,
    /// What it marks, for the legend ("hold").
    pub name: &'static str,
}

/// Vertical lines across `y_range` at each marker.
pub fn event_lines(
    chart: &mut Chart,
    markers: &[Marker],
    y_range: Range<f64>,
) -> Result<(), DrawError> {
    chart
        .draw_series(markers.iter().map(|m| {
            PathElement::new(
                vec![(m.t, y_range.start), (m.t, y_range.end)],
                m.colour.stroke_width(2),
            )
        }))
        .map_err(draw_err)?;
    Ok(())
}

/// One legend entry per kind of marker present (by name, in order of appearance).
pub fn marker_legend(chart: &mut Chart, markers: &[Marker]) -> Result<(), DrawError> {
    let mut seen: Vec<&str> = Vec::new();
    for m in markers {
        if seen.contains(&m.name) {
            continue;
        }
        seen.push(m.name);
        let style = m.colour.stroke_width(2);
        chart
            .draw_series(std::iter::empty::<PathElement<(f64, f64)>>())
            .map_err(draw_err)?
            .label(m.name)
            .legend(move |(x, y)| PathElement::new(vec![(x + 7, y - 6), (x + 7, y + 6)], style));
    }
    Ok(())
}

/// Shaded time spans `(start, end)` across `y_range` (holds).
pub fn spans(
    chart: &mut Chart,
    spans: &[(f64, f64)],
    y_range: Range<f64>,
    colour: RGBColor,
) -> Result<(), DrawError> {
    chart
        .draw_series(spans.iter().map(|&(a, b)| {
            Rectangle::new(
                [(a, y_range.start), (b, y_range.end)],
                colour.mix(0.15).filled(),
            )
        }))
        .map_err(draw_err)?;
    Ok(())
}

/// A line with a legend entry.
pub fn line(
    chart: &mut Chart,
    points: Vec<(f64, f64)>,
    style: ShapeStyle,
    label: &str,
) -> Result<(), DrawError> {
    chart
        .draw_series(LineSeries::new(points, style))
        .map_err(draw_err)?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], style));
    Ok(())
}

/// The chart's legend, boxed, in its upper right corner.
pub fn legend(chart: &mut Chart) -> Result<(), DrawError> {
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.85))
        .draw()
        .map_err(draw_err)
}

/// The range of `values` (finite ones), padded by 5 % (at least `min_pad`); `fallback` when
/// there are none.
pub fn padded_range(
    values: impl IntoIterator<Item = f64>,
    min_pad: f64,
    fallback: Range<f64>,
) -> Range<f64> {
    let (lo, hi) = values
        .into_iter()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return fallback;
    }
    let pad = ((hi - lo) * 0.05).max(min_pad);
    (lo - pad)..(hi + pad)
}
