//! Mapping edge time to host time from ping/pong exchanges.
//!
//! Each pong gives an NTP-style offset sample whose error is bounded by half its round trip.
//! Round trips vary (the edge answers between audio blocks, the OS schedules us), so the map
//! keeps, per time bucket, only the sample with the shortest round trip, and fits offset and
//! drift to those by least squares. The residual of that fit is what we report as the
//! alignment error.
//!
//! Only answers to pings this host sent enter the map: [`PingTracker`] keeps the pings in
//! flight, and a pong whose id and echoed send time match none of them, or whose round trip
//! exceeds [`MAX_RTT_US`], is counted and ignored (its offset could be anything).

use avp_protocol::edge_link::Pong;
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
    /// Edge time at host time `t_host_us` (the inverse of [`Self::to_host_us`]).
    pub fn to_edge_us(&self, t_host_us: u64) -> u64 {
        let t_host = t_host_us as f64;
        let t_ref = self.t_ref_host_us as f64;
        let t_edge = t_host + self.offset_us + self.drift_ppm * 1e-6 * (t_host - t_ref);
        t_edge.max(0.0) as u64
    }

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

/// Longest round trip a pong may have and still enter the map, µs: half of it bounds the
/// sample's error, and a ping unanswered for this long is forgotten.
pub const MAX_RTT_US: u64 = 250_000;
/// Pings remembered while in flight (at the default 50 ms interval, [`MAX_RTT_US`] spans 5).
const MAX_IN_FLIGHT: usize = 32;

/// Why a pong was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PongRejected {
    /// No ping in flight has its id and send time (a stray, a repeat, or a forgery).
    #[error("pong {0} answers no ping in flight")]
    Unmatched(u32),
    /// Its round trip exceeds [`MAX_RTT_US`], or the edge claims to have sent it before it
    /// received the ping.
    #[error("pong {id}: round trip {rtt_us} µs out of bounds")]
    RoundTrip {
        /// The ping id.
        id: u32,
        /// The round trip, µs.
        rtt_us: u64,
    },
}

/// The pings in flight, to pair each pong with the ping it answers.
#[derive(Debug, Default)]
pub struct PingTracker {
    /// (id, host send time), oldest first.
    in_flight: VecDeque<(u32, u64)>,
}

impl PingTracker {
    /// No pings in flight.
    pub fn new() -> Self {
        Self::default()
    }

    /// A ping with `id` left at host time `t_host_us`.
    pub fn sent(&mut self, id: u32, t_host_us: u64) {
        self.expire(t_host_us);
        if self.in_flight.len() == MAX_IN_FLIGHT {
            self.in_flight.pop_front();
        }
        self.in_flight.push_back((id, t_host_us));
    }

    /// Pairs `pong`, received at `t_rx_us`, with its ping (which it then retires) and returns
    /// its offset and round trip from the host's own record of the send time.
    pub fn answer(&mut self, pong: &Pong, t_rx_us: u64) -> Result<(i64, u64), PongRejected> {
        self.expire(t_rx_us);
        let at = self
            .in_flight
            .iter()
            .position(|&(id, t)| id == pong.id && t == pong.t_host_us)
            .ok_or(PongRejected::Unmatched(pong.id))?;
        self.in_flight.remove(at);
        let (offset, rtt_us) = pong.offset_and_rtt(t_rx_us);
        if pong.t_edge_tx_us < pong.t_edge_rx_us || rtt_us > MAX_RTT_US {
            return Err(PongRejected::RoundTrip {
                id: pong.id,
                rtt_us,
            });
        }
        Ok((offset, rtt_us))
    }

    /// Pings in flight.
    pub fn in_flight(&self) -> usize {
        self.in_flight.len()
    }

    fn expire(&mut self, now_us: u64) {
        while self
            .in_flight
            .front()
            .is_some_and(|&(_, t)| now_us.saturating_sub(t) > MAX_RTT_US)
        {
            self.in_flight.pop_front();
        }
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

    #[test]
    fn to_edge_inverts_to_host() {
        let mut map = ClockMap::new();
        simulate(&mut map, 5_000_000.0, 120.0, 10);
        let est = map.estimate().unwrap();
        for t in [1_000_000u64, 7_000_000, 30_000_000] {
            // Each direction truncates to whole microseconds.
            assert!(est.to_host_us(est.to_edge_us(t)).abs_diff(t) <= 2);
        }
    }

    fn pong(id: u32, t_host_us: u64, t_edge_us: u64) -> Pong {
        Pong {
            id,
            t_host_us,
            t_edge_rx_us: t_edge_us,
            t_edge_tx_us: t_edge_us + 50,
        }
    }

    #[test]
    fn only_answers_to_pings_in_flight_count_once() {
        let mut pings = PingTracker::new();
        pings.sent(1, 1_000_000);
        pings.sent(2, 1_050_000);
        // Right id, forged send time; unknown id; then the real answer, then its repeat.
        assert_eq!(
            pings.answer(&pong(1, 999_000, 9_000_000), 1_001_000),
            Err(PongRejected::Unmatched(1))
        );
        assert_eq!(
            pings.answer(&pong(7, 1_000_000, 9_000_000), 1_001_000),
            Err(PongRejected::Unmatched(7))
        );
        let (offset, rtt) = pings
            .answer(&pong(1, 1_000_000, 9_000_500), 1_001_000)
            .unwrap();
        assert_eq!((offset, rtt), (8_000_025, 950));
        assert_eq!(
            pings.answer(&pong(1, 1_000_000, 9_000_500), 1_001_000),
            Err(PongRejected::Unmatched(1))
        );
        // Ping 2 is answered just within the bound; ping 3 just after it, when it has been
        // forgotten; ping 4's edge claims to have answered before it heard it.
        assert!(pings
            .answer(&pong(2, 1_050_000, 9_100_000), 1_050_000 + MAX_RTT_US)
            .is_ok());
        pings.sent(3, 2_000_000);
        assert_eq!(
            pings.answer(&pong(3, 2_000_000, 9_100_000), 2_000_000 + MAX_RTT_US + 1),
            Err(PongRejected::Unmatched(3))
        );
        pings.sent(4, 3_000_000);
        let mut backwards = pong(4, 3_000_000, 9_100_000);
        backwards.t_edge_tx_us = backwards.t_edge_rx_us - 1;
        assert!(matches!(
            pings.answer(&backwards, 3_000_100),
            Err(PongRejected::RoundTrip { id: 4, .. })
        ));
        assert_eq!(pings.in_flight(), 0);
    }
}
