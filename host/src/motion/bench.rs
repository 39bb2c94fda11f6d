//! Figures of merit for the smoother, callable from `avp bench` and from
//! `host/benches/motion.rs`: jerk at chunk boundaries with Ruckig vs raw execution, and the
//! cost of one smoother step.
//!
//! The scenario imitates receding-horizon execution of a diffusion policy: a smooth
//! demonstration-like motion (sinusoids in position and yaw, a gripper closing half way),
//! sampled at 10 Hz into chunks of N_a + 1 actions every N_a · 100 ms, each chunk with its own
//! re-planning offset (the policy's sample-to-sample variation, a few mm and mrad) plus
//! per-action noise. Both executors get the same chunks at the same instants; jerk is the
//! third finite difference of the streamed positions (and rotation vectors), so the two are
//! measured the same way.

use std::fmt;
use std::time::Instant;

use avp_protocol::rng::SplitMix64;
use nalgebra::{UnitQuaternion, Vector3};

use super::raw::RawExecutor;
use super::{Pose, Seconds, Smoother, SmootherConfig, TimedActions, CONTROL_PERIOD};

/// The synthetic chunk stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scenario {
    /// Number of chunks.
    pub chunks: usize,
    /// Streaming rate, Hz.
    pub rate_hz: f64,
    /// Standard deviation of each chunk's position offset (m).
    pub replan_offset: f64,
    /// Standard deviation of each chunk's yaw offset (rad).
    pub replan_yaw: f64,
    /// Standard deviation of per-action position noise (m).
    pub action_noise: f64,
    /// Half-width of the window around each boundary that counts as "at the boundary" (s).
    pub window: f64,
    /// Seed of the noise.
    pub seed: u64,
}

impl Default for Scenario {
    /// 20 chunks at 1 kHz, 3 mm / 10 mrad re-planning offsets, 0.5 mm action noise, ±50 ms.
    fn default() -> Self {
        Self {
            chunks: 20,
            rate_hz: 1000.0,
            replan_offset: 0.003,
            replan_yaw: 0.01,
            action_noise: 0.0005,
            window: 0.05,
            seed: 7,
        }
    }
}

/// Maximum and root-mean-square of a jerk magnitude.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct JerkStats {
    /// Largest |jerk|.
    pub max: f64,
    /// RMS of |jerk|.
    pub rms: f64,
}

/// Jerk near chunk boundaries, Ruckig vs raw linear interpolation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoundaryJerk {
    /// The scenario measured.
    pub scenario: Scenario,
    /// Translational jerk of the smoother's setpoints (m/s³).
    pub ruckig: JerkStats,
    /// Translational jerk of raw execution (m/s³).
    pub raw: JerkStats,
    /// Rotational jerk of the smoother (rad/s³).
    pub ruckig_rotation: JerkStats,
    /// Rotational jerk of raw execution (rad/s³).
    pub raw_rotation: JerkStats,
    /// Largest position gap between the smoother and raw execution (m): how much the
    /// smoothing deviates from the actions.
    pub max_deviation: f64,
}

impl fmt::Display for BoundaryJerk {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = &self.scenario;
        writeln!(
            f,
            "jerk within ±{:.0} ms of {} chunk boundaries at {:.0} Hz:",
            s.window * 1e3,
            s.chunks.saturating_sub(1),
            s.rate_hz
        )?;
        writeln!(f, "  {:<22} {:>14} {:>14}", "", "max", "RMS")?;
        let row = |f: &mut fmt::Formatter<'_>, name: &str, j: &JerkStats, unit: &str| {
            writeln!(
                f,
                "  {name:<22} {:>10.1} {unit} {:>10.1} {unit}",
                j.max, j.rms
            )
        };
        row(f, "ruckig, translation", &self.ruckig, "m/s³")?;
        row(f, "raw, translation", &self.raw, "m/s³")?;
        row(f, "ruckig, rotation", &self.ruckig_rotation, "rad/s³")?;
        row(f, "raw, rotation", &self.raw_rotation, "rad/s³")?;
        write!(
            f,
            "  largest ruckig − raw position gap: {:.1} mm",
            self.max_deviation * 1e3
        )
    }
}

/// Cost of [`Smoother::step`] while tracking.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepCost {
    /// Steps timed.
    pub steps: usize,
    /// Mean wall time per step, µs.
    pub mean_us: f64,
    /// 99th percentile, µs.
    pub p99_us: f64,
    /// Worst, µs.
    pub max_us: f64,
}

impl fmt::Display for StepCost {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "smoother step: mean {:.1} µs, p99 {:.1} µs, max {:.1} µs over {} steps",
            self.mean_us, self.p99_us, self.max_us, self.steps
        )
    }
}

/// Deterministic normal noise (SplitMix64 + Box–Muller), so figures are reproducible.
struct Noise(SplitMix64);

impl Noise {
    fn normal(&mut self) -> f64 {
        let (u, v) = (self.0.unit().max(1e-300), self.0.unit());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }

    fn vector(&mut self, sigma: f64) -> Vector3<f64> {
        Vector3::new(self.normal(), self.normal(), self.normal()) * sigma
    }
}

/// The demonstration the chunks sample: position (m), orientation, closure at time `t`.
pub fn demo_pose(t: f64) -> Pose {
    use std::f64::consts::{PI, TAU};
    let p = Vector3::new(
        0.5 + 0.10 * (TAU * 0.25 * t).sin(),
        0.12 * (TAU * 0.18 * t).sin(),
        0.30 + 0.06 * (TAU * 0.30 * t).cos(),
    );
    let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI);
    let yaw = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.5 * (TAU * 0.2 * t).sin());
    let closure = if t > 4.0 { 1.0 } else { 0.0 };
    Pose::new(p, yaw * down, closure)
}

/// The scenario's chunks: `(arrival time, chunk)`.
pub fn scenario_chunks(s: &Scenario, executed: usize) -> Vec<(Seconds, TimedActions)> {
    let mut noise = Noise(SplitMix64::new(s.seed));
    let period = CONTROL_PERIOD.0 * executed as f64;
    (0..s.chunks)
        .map(|j| {
            let t_arrive = j as f64 * period;
            let offset = noise.vector(s.replan_offset);
            let yaw =
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), noise.normal() * s.replan_yaw);
            let actions: Vec<_> = (1..=executed + 1)
                .map(|k| {
                    let t = t_arrive + k as f64 * CONTROL_PERIOD.0;
                    let pose = demo_pose(t);
                    let p = pose.position + offset + noise.vector(s.action_noise);
                    Pose::new(p, yaw * pose.orientation, pose.closure).to_vec10()
                })
                .collect();
            let chunk = TimedActions::uniform(
                Seconds(t_arrive + CONTROL_PERIOD.0),
                CONTROL_PERIOD,
                &actions,
            );
            (Seconds(t_arrive), chunk)
        })
        .collect()
}

/// Streams the scenario through the smoother and the raw executor and measures jerk around
/// the chunk boundaries (every boundary but the first chunk's arrival from rest).
pub fn boundary_jerk(s: &Scenario) -> BoundaryJerk {
    let config = SmootherConfig {
        rate_hz: s.rate_hz,
        ..SmootherConfig::default()
    };
    let chunks = scenario_chunks(s, config.executed_actions);
    let start = demo_pose(CONTROL_PERIOD.0);
    let mut smoother =
        Smoother::new(config, Seconds(0.0), start).expect("the default configuration is valid");
    let mut raw = RawExecutor::new(start, config.executed_actions);
    let dt = 1.0 / s.rate_hz;
    let end = chunks.last().map_or(0.0, |c| c.0 .0) + 0.9;
    let steps = (end / dt).ceil() as usize;
    let (mut smooth_p, mut smooth_r, mut raw_p, mut raw_r) = (vec![], vec![], vec![], vec![]);
    let mut next = 0;
    let mut max_deviation: f64 = 0.0;
    for k in 0..=steps {
        let now = Seconds(k as f64 * dt);
        while next < chunks.len() && chunks[next].0 .0 <= now.0 + 1e-12 {
            let _ = smoother.set_chunk(&chunks[next].1);
            raw.set_chunk(now, &chunks[next].1);
            next += 1;
        }
        let sp = smoother.step(now);
        let rp = raw.step(now);
        max_deviation = max_deviation.max((sp.pose.position - rp.position).norm());
        smooth_p.push(sp.pose.position);
        raw_p.push(rp.position);
        smooth_r.push(sp.pose.orientation);
        raw_r.push(rp.orientation);
    }
    let boundaries: Vec<f64> = chunks.iter().skip(1).map(|c| c.0 .0).collect();
    let in_window = |t: f64| boundaries.iter().any(|b| (t - b).abs() <= s.window);
    BoundaryJerk {
        scenario: *s,
        ruckig: jerk_stats(&third_differences(&smooth_p, dt), &in_window),
        raw: jerk_stats(&third_differences(&raw_p, dt), &in_window),
        ruckig_rotation: jerk_stats(&rotation_jerk(&smooth_r, dt), &in_window),
        raw_rotation: jerk_stats(&rotation_jerk(&raw_r, dt), &in_window),
        max_deviation,
    }
}

/// Times [`Smoother::step`] over the scenario (tracking all along), `repeats` times.
pub fn step_cost(s: &Scenario, repeats: usize) -> StepCost {
    let config = SmootherConfig {
        rate_hz: s.rate_hz,
        ..SmootherConfig::default()
    };
    let chunks = scenario_chunks(s, config.executed_actions);
    let dt = 1.0 / s.rate_hz;
    let mut times = Vec::new();
    for _ in 0..repeats.max(1) {
        let start = demo_pose(CONTROL_PERIOD.0);
        let mut smoother =
            Smoother::new(config, Seconds(0.0), start).expect("valid default configuration");
        let mut next = 0;
        let end = chunks.last().map_or(0.0, |c| c.0 .0) + 0.8;
        let mut k = 0;
        while (k as f64) * dt < end {
            let now = Seconds(k as f64 * dt);
            while next < chunks.len() && chunks[next].0 .0 <= now.0 + 1e-12 {
                let _ = smoother.set_chunk(&chunks[next].1);
                next += 1;
            }
            let t0 = Instant::now();
            std::hint::black_box(smoother.step(now));
            times.push(t0.elapsed().as_secs_f64() * 1e6);
            k += 1;
        }
    }
    times.sort_by(f64::total_cmp);
    let n = times.len();
    StepCost {
        steps: n,
        mean_us: times.iter().sum::<f64>() / n as f64,
        p99_us: times[(n * 99 / 100).min(n - 1)],
        max_us: times[n - 1],
    }
}

/// Third differences `(x[k+3] − 3x[k+2] + 3x[k+1] − x[k]) / dt³`, stamped at the middle.
fn third_differences(x: &[Vector3<f64>], dt: f64) -> Vec<(f64, Vector3<f64>)> {
    x.windows(4)
        .enumerate()
        .map(|(k, w)| {
            (
                (k as f64 + 1.5) * dt,
                (w[3] - w[2] * 3.0 + w[1] * 3.0 - w[0]) / (dt * dt * dt),
            )
        })
        .collect()
}

/// Rotational jerk: third differences of the rotation vectors relative to the first of each
/// window of four (the chart is local, so no wrap).
fn rotation_jerk(r: &[UnitQuaternion<f64>], dt: f64) -> Vec<(f64, Vector3<f64>)> {
    r.windows(4)
        .enumerate()
        .map(|(k, w)| {
            let inv = w[0].inverse();
            let phi: Vec<Vector3<f64>> = w.iter().map(|q| (q * inv).scaled_axis()).collect();
            (
                (k as f64 + 1.5) * dt,
                (phi[3] - phi[2] * 3.0 + phi[1] * 3.0 - phi[0]) / (dt * dt * dt),
            )
        })
        .collect()
}

fn jerk_stats(j: &[(f64, Vector3<f64>)], keep: &dyn Fn(f64) -> bool) -> JerkStats {
    let kept: Vec<f64> = j
        .iter()
        .filter(|(t, _)| keep(*t))
        .map(|(_, v)| v.norm())
        .collect();
    if kept.is_empty() {
        return JerkStats::default();
    }
    JerkStats {
        max: kept.iter().copied().fold(0.0, f64::max),
        rms: (kept.iter().map(|v| v * v).sum::<f64>() / kept.len() as f64).sqrt(),
    }
}
