//! Mapping edge time to host time from ping/pong exchanges.
//!
//! Each pong gives an NTP-style offset sample whose error is bounded by half its round trip.
//! Round trips vary (the edge answers between audio blocks, the OS schedules us), so the map
//! keeps, per time bucket, only the sample with the shortest round trip, and fits offset and
//! drift to those by least squares. The residual of that fit is what we report as the
//! alignment error.

use std::collections::VecDeque;

/// Length of a bucket: one min-RTT sample per bucket enters the fit.
const BUCKET_US: u64 = 1_000_000;
/// Buckets kept: the fit spans the last ~30 s, long enough to see drift in ppm.
const BUCKETS: usize = 30;

/// One kept offset sample.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Sample {
    t_host_us: u64,
    offset_us: f64,
    rtt_us: u64,
}

/// The current edge→host mapping.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ClockEstimate {
    /// Edge clock minus host clock at `t_ref_host_us`, µs.
    pub offset_us: f64,
    /// Edge clock rate error, ppm (positive: the edge runs fast).
    pub drift_ppm: f64,
    /// RMS distance of the kept samples from the fit, µs.
    pub residual_us: f64,
    /// Shortest round trip among the kept samples, µs (half of it bounds a sample's error).
    pub best_rtt_us: u64,
    /// Samples in the fit.
    pub samples: usize,
    t_ref_host_us: u64,
}

impl ClockEstimate {
    /// Host time of an edge timestamp.
    pub fn to_host_us(&self, t_edge_us: u64) -> u64 {
        // t_edge = t_host + offset + drift·(t_host − t_ref), solved for t_host.
        let rate = 1.0 + self.drift_ppm * 1e-6;
        let t_ref = self.t_ref_host_us as f64;
        let t_host = (t_edge_us as f64 - self.offset_us + t_ref * self.drift_ppm * 1e-6) / rate;
        t_host.max(0.0) as u64
    }
}

/// Accumulates pong samples and fits the mapping.
#[derive(Debug, Default)]
pub struct ClockMap {
    buckets: VecDeque<Sample>,
    estimate: Option<ClockEstimate>,
}

impl ClockMap {
    /// A map with no samples.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one exchange: `offset_us` and `rtt_us` from [`Pong::offset_and_rtt`], received at
    /// host time `t_host_us`.
    ///
    /// [`Pong::offset_and_rtt`]: avp_protocol::edge_link::Pong::offset_and_rtt
    pub fn add(&mut self, t_host_us: u64, offset_us: i64, rtt_us: u64) {
        let sample = Sample {
            t_host_us,
            offset_us: offset_us as f64,
            rtt_us,
        };
        let bucket = t_host_us / BUCKET_US;
        match self.buckets.back_mut() {
            Some(last) if last.t_host_us / BUCKET_US == bucket => {
                if rtt_us < last.rtt_us {
                    *last = sample;
                }
            }
            _ => {
                self.buckets.push_back(sample);
                if self.buckets.len() > BUCKETS {
                    self.buckets.pop_front();
                }
            }
        }
        self.estimate = fit(&self.buckets);
    }

    /// Forgets everything (the edge rebooted: its clock restarted).
    pub fn reset(&mut self) {
        self.buckets.clear();
        self.estimate = None;
    }

    /// The current mapping, once there is at least one sample.
    pub fn estimate(&self) -> Option<ClockEstimate> {
        self.estimate
    }
}

/// Least-squares line through the samples (offset only, with one or two samples' worth of
/// span too short to tell drift from jitter).
fn fit(samples: &VecDeque<Sample>) -> Option<ClockEstimate> {
    let n = samples.len();
    let first = samples.front()?;
    let last = samples.back()?;
    let t_ref = last.t_host_us;
    let best_rtt_us = samples.iter().map(|s| s.rtt_us).min().unwrap_or(0);
    let xs: Vec<f64> = samples
        .iter()
        .map(|s| s.t_host_us as f64 - t_ref as f64)
        .collect();
    let ys: Vec<f64> = samples.iter().map(|s| s.offset_us).collect();
    let (mx, my) = (mean(&xs), mean(&ys));
    let sxx: f64 = xs.iter().map(|x| (x - mx).powi(2)).sum();
    let long_enough = n >= 3 && last.t_host_us - first.t_host_us >= 2 * BUCKET_US;
    let slope = if long_enough && sxx > 0.0 {
        xs.iter()
            .zip(&ys)
            .map(|(x, y)| (x - mx) * (y - my))
            .sum::<f64>()
            / sxx
    } else {
        0.0
    };
    let offset_at_ref = my - slope * mx;
    let residual = (xs
        .iter()
        .zip(&ys)
        .map(|(x, y)| (y - (offset_at_ref + slope * x)).powi(2))
        .sum::<f64>()
        / n as f64)
        .sqrt();
    Some(ClockEstimate {
        offset_us: offset_at_ref,
        drift_ppm: slope * 1e6,
        residual_us: residual,
        best_rtt_us,
        samples: n,
        t_ref_host_us: t_ref,
    })
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exchanges with a known offset and drift, and round trips that vary.
    fn simulate(map: &mut ClockMap, offset_us: f64, drift_ppm: f64, seconds: u64) {
        for k in 0..seconds * 5 {
            let t_host = 1_000_000 + k * 200_000;
            let rtt = 200 + (k * 7919 % 5000); // 0.2–5.2 ms, pseudo-random
                                               // The edge stamps the ping halfway through the round trip, plus asymmetry noise
                                               // that a long round trip allows.
            let true_offset = offset_us + drift_ppm * 1e-6 * t_host as f64;
            let asym = ((k * 104_729) % 1000) as f64 / 1000.0 - 0.5;
            let measured = true_offset + asym * rtt as f64;
            map.add(t_host, measured.round() as i64, rtt);
        }
    }

    #[test]
    fn recovers_offset_and_drift_within_a_millisecond() {
        let mut map = ClockMap::new();
        simulate(&mut map, 123_456.0, 80.0, 40);
        let est = map.estimate().unwrap();
        assert!(
            (est.drift_ppm - 80.0).abs() < 20.0,
            "drift {}",
            est.drift_ppm
        );
        for t_host in [30_000_000u64, 40_000_000] {
            let t_edge = (t_host as f64 + 123_456.0 + 80e-6 * t_host as f64) as u64;
            let err = est.to_host_us(t_edge) as i64 - t_host as i64;
            assert!(err.abs() < 1_000, "alignment error {err} µs at {t_host}");
        }
        assert!(est.residual_us < 1_000.0);
    }

    #[test]
    fn a_single_sample_gives_an_offset_only() {
        let mut map = ClockMap::new();
        map.add(5_000_000, -2_000, 400);
        let est = map.estimate().unwrap();
        assert_eq!(est.drift_ppm, 0.0);
        assert_eq!(est.to_host_us(10_000_000), 10_002_000);
        map.reset();
        assert!(map.estimate().is_none());
    }
}
