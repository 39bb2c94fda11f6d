//! `avp-hil render`: what a person wants to see of one episode of a store, as SVG files:
//! the spectrogram of the wire frames with onsets marked, the decisive state over time (air
//! column or door angle, from the simulator's record under `hil/`), the end-effector path, and
//! a point-cloud snapshot.

use std::path::{Path, PathBuf};

use avp_dataset::{Episode, ReplayBuffer};
use avp_host::figure::{spectrogram_panel, viridis};
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::data::collect::{read_sidecar, Sidecar, TraceName};
use crate::error::HilError;
use crate::sim::world::{CONTROL_HZ, FRAMES_PER_STEP};

/// Arguments of `avp-hil render`.
#[derive(Debug, Clone, clap::Args)]
pub struct RenderArgs {
    /// The store (PATH.zarr).
    pub store: PathBuf,
    /// Episode to draw (0-based).
    #[arg(long, default_value_t = 0)]
    pub episode: usize,
    /// Output directory (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Control step of the point-cloud snapshot (default: the middle of the episode).
    #[arg(long)]
    pub step: Option<usize>,
}

/// A plotting failure as the bench reports it.
pub fn draw_err<E: std::fmt::Debug>(e: E) -> HilError {
    avp_host::figure::draw_err(e).into()
}

/// Draws the episode; returns the files written.
pub fn run(args: &RenderArgs) -> Result<Vec<PathBuf>, HilError> {
    let buf = ReplayBuffer::open(&args.store)
        .map_err(|e| HilError::BadInput(format!("{}: {e}", args.store.display())))?;
    let range = buf.episode_range(args.episode).ok_or_else(|| {
        HilError::BadInput(format!(
            "{}: no episode {} (it has {})",
            args.store.display(),
            args.episode,
            buf.n_episodes()
        ))
    })?;
    let ep = buf.read_rows(range)?;
    std::fs::create_dir_all(&args.out)
        .map_err(|e| HilError::BadInput(format!("{}: cannot create: {e}", args.out.display())))?;
    let meta = buf.episode_meta(args.episode);
    let title = meta.map_or_else(
        || format!("episode {}", args.episode),
        |m| {
            format!(
                "episode {} — {} {} seed {} — outcome {:.4}",
                args.episode, m.task, m.container, m.seed, m.outcome
            )
        },
    );
    let mut files = Vec::new();
    let f = args.out.join("spectrogram.svg");
    spectrogram(&ep, &title, &f)?;
    files.push(f);
    if let Some(side) = read_sidecar(&args.store, args.episode)? {
        let f = args.out.join("task_state.svg");
        task_state(&side, &title, &f)?;
        files.push(f);
    } else {
        tracing::warn!("no simulator record for this episode: skipping task_state.svg");
    }
    let f = args.out.join("ee_path.svg");
    ee_path(&ep, &title, &f)?;
    files.push(f);
    let step = args
        .step
        .unwrap_or(ep.len() / 2)
        .min(ep.len().saturating_sub(1));
    let f = args.out.join("point_cloud.svg");
    point_cloud(&ep, step, &title, &f)?;
    files.push(f);
    Ok(files)
}

fn spectrogram(ep: &Episode, title: &str, path: &Path) -> Result<(), HilError> {
    let n_mels = avp_edge::N_MELS;
    let frames = ep.audio_mel.len() / n_mels;
    let hop_s = 1.0 / (CONTROL_HZ as f64 * FRAMES_PER_STEP as f64);
    let t_max = (frames as f64 * hop_s).max(hop_s);
    let root = SVGBackend::new(path, (1100, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let (top, bottom) = root.split_vertically(500);
    let caption = format!("{title}: log-Mel (wire frames)");
    let mut chart = spectrogram_panel(&top, &caption, &ep.audio_mel, 0.0, 0.0..t_max)?;
    let onsets: Vec<f64> = ep
        .onset
        .iter()
        .enumerate()
        .filter(|(_, &o)| o != 0)
        .map(|(i, _)| i as f64 * hop_s)
        .collect();
    chart
        .draw_series(onsets.iter().map(|&t| {
            PathElement::new(
                vec![(t, n_mels as f64 - 3.0), (t, n_mels as f64)],
                RED.stroke_width(2),
            )
        }))
        .map_err(draw_err)?;
    onset_panel(&bottom, ep, hop_s, t_max, &onsets)?;
    root.present().map_err(draw_err)
}

fn onset_panel(
    area: &DrawingArea<SVGBackend, Shift>,
    ep: &Episode,
    hop_s: f64,
    t_max: f64,
    onsets: &[f64],
) -> Result<(), HilError> {
    let s_max = ep.onset_strength.iter().cloned().fold(1.0f32, f32::max) as f64;
    let mut chart = ChartBuilder::on(area)
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..t_max, 0.0..s_max * 1.1)
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("onset strength (dB)")
        .draw()
        .map_err(draw_err)?;
    let line = ep
        .onset_strength
        .iter()
        .enumerate()
        .map(|(i, &s)| (i as f64 * hop_s, s as f64));
    chart
        .draw_series(LineSeries::new(line, &BLUE))
        .map_err(draw_err)?;
    chart
        .draw_series(
            onsets
                .iter()
                .map(|&t| PathElement::new(vec![(t, 0.0), (t, s_max * 1.1)], RED.mix(0.6))),
        )
        .map_err(draw_err)?
        .label("onset")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], RED));
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .draw()
        .map_err(draw_err)?;
    Ok(())
}

fn task_state(side: &Sidecar, title: &str, path: &Path) -> Result<(), HilError> {
    let trace = &side.trace;
    let (label, scale) = match side.trace_name {
        TraceName::AirColumnM => ("air column (cm)", 100.0),
        TraceName::DoorAngleRad => ("door angle (deg)", 180.0 / std::f64::consts::PI),
    };
    let ys: Vec<(f64, f64)> = trace
        .iter()
        .enumerate()
        .map(|(i, v)| (i as f64 / CONTROL_HZ as f64, v * scale))
        .collect();
    let t_max = (trace.len() as f64 / CONTROL_HZ as f64).max(0.1);
    let y_max = ys.iter().map(|p| p.1).fold(1.0f64, f64::max) * 1.1;
    let y_min = ys.iter().map(|p| p.1).fold(0.0f64, f64::min);
    let root = SVGBackend::new(path, (1000, 450)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let outcome = serde_json::to_string(&side.outcome).unwrap_or_default();
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("{title}\n{outcome}"), ("sans-serif", 14))
        .margin(12)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..t_max, y_min..y_max)
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc(label)
        .draw()
        .map_err(draw_err)?;
    chart
        .draw_series(LineSeries::new(ys, BLUE.stroke_width(2)))
        .map_err(draw_err)?;
    root.present().map_err(draw_err)
}

fn ee_path(ep: &Episode, title: &str, path: &Path) -> Result<(), HilError> {
    let rows = |v: &[f32]| -> Vec<[f64; 10]> {
        v.chunks_exact(10)
            .map(|r| std::array::from_fn(|i| r[i] as f64))
            .collect()
    };
    let (state, action) = (rows(&ep.state), rows(&ep.action));
    let all: Vec<&[f64; 10]> = state.iter().chain(action.iter()).collect();
    let bound = |a: usize| {
        let lo = all.iter().map(|r| r[a]).fold(f64::INFINITY, f64::min);
        let hi = all.iter().map(|r| r[a]).fold(f64::NEG_INFINITY, f64::max);
        let pad = ((hi - lo) * 0.1).max(0.01);
        (lo - pad)..(hi + pad)
    };
    let root = SVGBackend::new(path, (1100, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let (left, right) = root.split_horizontally(520);
    let mut top = ChartBuilder::on(&left)
        .caption(
            format!("{title}: end effector, top view"),
            ("sans-serif", 13),
        )
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(bound(0), bound(1))
        .map_err(draw_err)?;
    top.configure_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .draw()
        .map_err(draw_err)?;
    top.draw_series(LineSeries::new(
        action.iter().map(|r| (r[0], r[1])),
        RED.mix(0.5),
    ))
    .map_err(draw_err)?
    .label("target")
    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], RED));
    top.draw_series(LineSeries::new(
        state.iter().map(|r| (r[0], r[1])),
        BLUE.stroke_width(2),
    ))
    .map_err(draw_err)?
    .label("measured")
    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLUE));
    if let (Some(s), Some(e)) = (state.first(), state.last()) {
        top.draw_series([
            Circle::new((s[0], s[1]), 5, GREEN.filled()),
            Circle::new((e[0], e[1]), 5, BLACK.filled()),
        ])
        .map_err(draw_err)?;
    }
    top.configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE)
        .draw()
        .map_err(draw_err)?;
    let t_max = (state.len() as f64 / CONTROL_HZ as f64).max(0.1);
    let mut side = ChartBuilder::on(&right)
        .caption("height and closure over time", ("sans-serif", 13))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..t_max, 0.0..1.05f64)
        .map_err(draw_err)?;
    side.configure_mesh()
        .x_desc("time (s)")
        .y_desc("z (m) / closure")
        .draw()
        .map_err(draw_err)?;
    let t = |i: usize| i as f64 / CONTROL_HZ as f64;
    side.draw_series(LineSeries::new(
        state.iter().enumerate().map(|(i, r)| (t(i), r[2])),
        BLUE.stroke_width(2),
    ))
    .map_err(draw_err)?
    .label("z")
    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLUE));
    side.draw_series(LineSeries::new(
        state.iter().enumerate().map(|(i, r)| (t(i), r[9])),
        MAGENTA,
    ))
    .map_err(draw_err)?
    .label("closure")
    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], MAGENTA));
    side.configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE)
        .draw()
        .map_err(draw_err)?;
    root.present().map_err(draw_err)
}

fn point_cloud(ep: &Episode, step: usize, title: &str, path: &Path) -> Result<(), HilError> {
    let n = ep.n_points;
    let pts: Vec<[f64; 3]> = ep.point_cloud[step * n * 3..(step + 1) * n * 3]
        .chunks_exact(3)
        .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
        .collect();
    let range = |a: usize| {
        let lo = pts.iter().map(|p| p[a]).fold(f64::INFINITY, f64::min);
        let hi = pts.iter().map(|p| p[a]).fold(f64::NEG_INFINITY, f64::max);
        let pad = ((hi - lo) * 0.05).max(0.01);
        (lo - pad)..(hi + pad)
    };
    let (z_lo, z_hi) = (range(2).start, range(2).end);
    let colour = |z: f64| viridis((z - z_lo) / (z_hi - z_lo).max(1e-6));
    let root = SVGBackend::new(path, (1100, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let (left, right) = root.split_horizontally(550);
    let caption = format!(
        "{title}: cloud at t = {:.1} s ({n} points), top view",
        step as f64 / CONTROL_HZ as f64
    );
    let mut top = ChartBuilder::on(&left)
        .caption(caption, ("sans-serif", 13))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(range(0), range(1))
        .map_err(draw_err)?;
    top.configure_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .draw()
        .map_err(draw_err)?;
    top.draw_series(
        pts.iter()
            .map(|p| Circle::new((p[0], p[1]), 2, colour(p[2]).filled())),
    )
    .map_err(draw_err)?;
    let mut side = ChartBuilder::on(&right)
        .caption("side view (colour: height)", ("sans-serif", 13))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(range(0), range(2))
        .map_err(draw_err)?;
    side.configure_mesh()
        .x_desc("x (m)")
        .y_desc("z (m)")
        .draw()
        .map_err(draw_err)?;
    side.draw_series(
        pts.iter()
            .map(|p| Circle::new((p[0], p[2]), 2, colour(p[2]).filled())),
    )
    .map_err(draw_err)?;
    root.present().map_err(draw_err)
}
