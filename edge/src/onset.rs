//! Causal onset detector on log-Mel frames, cheap enough for the MCU.
//!
//! 1. **Strength** (spectral flux): for frame k, the mean over the 64 bands of the positive
//!    dB rise from frame k−1, `s_k = mean_b max(0, x_k[b] − x_{k−1}[b])`; `s_0 = 0`.
//! 2. **Adaptive threshold**: `median(s_{p−31} … s_{p−1}) + 1.5 dB`, the lower median of the
//!    up to [`MEDIAN_LEN`] strengths before the candidate, so it follows the background's flux
//!    level (steady noise gives ~1.3 dB) without being pulled up by the impacts themselves.
//! 3. **Peak picking** with one frame of look-ahead: frame p is an onset when
//!    `s_p > threshold`, `s_p > s_{p−1}`, `s_p ≥ s_{p+1}`, at least [`REFRACTORY_FRAMES`]
//!    after the previous onset and at least [`WARMUP_FRAMES`] into the stream. The decision is
//!    taken, and the `onset` flag raised, on frame p+1 (10 ms of look-ahead beyond the
//!    analysis window, within the 30 ms allowed).
//!
//! **Timing**: the attack of an impact lies on average 20 ms after the start of the frame
//! whose strength peaks ([`PEAK_TO_ONSET_US`], measured on the tuning clips: 10th–90th
//! percentile 16–25 ms): that is the first frame whose last ~12 ms, where the Hann window is
//! still large, contain the attack. With the one-frame decision delay, the onset time is the
//! flagged frame's `t_us` plus [`ONSET_TIME_CORRECTION_US`] = 20 ms − 10 ms = +10 ms.
//!
//! Tuned on the `tune` fixture clips (impacts in room noise at 20/10/3 dB SNR) and checked on
//! a held-out set with another seed; see `edge/README.md` for the figures.

use crate::{HOP_US, N_MELS};

/// Number of past strengths the adaptive threshold takes the median of.
pub const MEDIAN_LEN: usize = 31;
/// Margin above the running median, in dB of mean positive rise.
pub const THRESHOLD_MARGIN_DB: f32 = 1.5;
/// Minimum distance between two onsets, in frames (60 ms).
pub const REFRACTORY_FRAMES: u32 = 6;
/// Frames at the start of a stream in which no onset is reported, while the median fills.
pub const WARMUP_FRAMES: u32 = 10;
/// Frames between a strength peak and the frame that carries its onset flag.
pub const LOOKAHEAD_FRAMES: u32 = 1;
/// Time from the start of the peak-strength frame to the onset it marks, in µs.
pub const PEAK_TO_ONSET_US: i32 = 20_000;
/// Microseconds to add to the `t_us` of the frame that carries an onset flag to get the
/// onset's time (the peak offset minus the look-ahead delay); `i32` like the wire's
/// `DspConfig::onset_offset_us`.
pub const ONSET_TIME_CORRECTION_US: i32 =
    PEAK_TO_ONSET_US - LOOKAHEAD_FRAMES as i32 * HOP_US as i32;

/// What the detector says about one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct OnsetDecision {
    /// This frame's onset strength (mean positive dB rise over the bands).
    pub strength: f32,
    /// An onset was detected at the previous frame's peak (see [`ONSET_TIME_CORRECTION_US`]).
    pub onset: bool,
}

/// Streaming onset detector: push one log-Mel frame per hop.
#[derive(Clone, Debug)]
pub struct OnsetDetector {
    prev_frame: [f32; N_MELS],
    /// Frames pushed so far, saturating: only compared with small constants, so a stream of
    /// any length is fine.
    frames: u32,
    /// s_{p−1} and s_p for the current candidate p = newest − 1.
    before_candidate: f32,
    candidate: f32,
    /// p − (frame of the last onset peak), saturating; `u32::MAX` before the first onset.
    since_onset: u32,
    median: RunningMedian,
    /// Margin above the running median (the host may change it: `Configure`).
    margin_db: f32,
    /// Minimum frames between onsets (the host may change it: `Configure`).
    refractory_frames: u32,
}

impl Default for OnsetDetector {
    fn default() -> Self {
        Self::new()
    }
}

impl OnsetDetector {
    /// A detector at the start of a stream.
    pub const fn new() -> Self {
        Self {
            prev_frame: [0.0; N_MELS],
            frames: 0,
            before_candidate: 0.0,
            candidate: 0.0,
            since_onset: u32::MAX,
            median: RunningMedian::new(),
            margin_db: THRESHOLD_MARGIN_DB,
            refractory_frames: REFRACTORY_FRAMES,
        }
    }

    /// Sets the threshold margin above the running median (dB of mean rise); a negative or
    /// non-finite value keeps the current one.
    pub fn set_threshold(&mut self, margin_db: f32) {
        if margin_db.is_finite() && margin_db >= 0.0 {
            self.margin_db = margin_db;
        }
    }

    /// Sets the refractory time, rounded to whole hops.
    pub fn set_refractory_ms(&mut self, ms: u16) {
        self.refractory_frames = u32::from(ms).div_ceil((HOP_US / 1000) as u32);
    }

    /// The threshold margin in use (dB).
    pub fn threshold(&self) -> f32 {
        self.margin_db
    }

    /// The refractory time in use (ms).
    pub fn refractory_ms(&self) -> u16 {
        (self.refractory_frames * (HOP_US / 1000) as u32).min(u32::from(u16::MAX)) as u16
    }

    /// Takes frame k's log-Mel dB values, returns its strength and whether frame k−1 was an
    /// onset peak.
    pub fn push(&mut self, mel_db: &[f32; N_MELS]) -> OnsetDecision {
        let strength = if self.frames == 0 {
            0.0
        } else {
            flux(&self.prev_frame, mel_db)
        };
        self.prev_frame = *mel_db;
        let onset = self.frames >= 1 && self.decide(strength);
        if self.frames >= 1 {
            // The candidate joins the history only after being judged against it.
            self.median.push(self.candidate);
            self.before_candidate = self.candidate;
        }
        self.candidate = strength;
        self.frames = self.frames.saturating_add(1);
        OnsetDecision { strength, onset }
    }

    /// Is the candidate p = k−1 an onset, now that s_k (`next`) is known?
    fn decide(&mut self, next: f32) -> bool {
        let s = self.candidate;
        // p = frames − 1 >= WARMUP_FRAMES.
        let warm = self.frames > WARMUP_FRAMES;
        let is_peak = s > self.before_candidate && s >= next;
        let above = s > self.median.median() + self.margin_db;
        let rested = self.since_onset >= self.refractory_frames;
        let onset = warm && is_peak && above && rested;
        self.since_onset = if onset {
            1
        } else {
            self.since_onset.saturating_add(1)
        };
        onset
    }
}

/// Mean over the bands of the positive dB rise from `prev` to `cur`.
pub fn flux(prev: &[f32; N_MELS], cur: &[f32; N_MELS]) -> f32 {
    let mut sum = 0.0f32;
    for (&a, &b) in prev.iter().zip(cur.iter()) {
        let rise = b - a;
        if rise > 0.0 {
            sum += rise;
        }
    }
    sum * (1.0 / N_MELS as f32)
}

/// Lower median of the last [`MEDIAN_LEN`] values, kept as a ring (for age) plus a sorted copy
/// (for rank): each push is one linear removal and one linear insertion, ~2·31 steps.
#[derive(Clone, Debug)]
struct RunningMedian {
    ring: [f32; MEDIAN_LEN],
    sorted: [f32; MEDIAN_LEN],
    len: usize,
    next: usize,
}

impl RunningMedian {
    const fn new() -> Self {
        Self {
            ring: [0.0; MEDIAN_LEN],
            sorted: [0.0; MEDIAN_LEN],
            len: 0,
            next: 0,
        }
    }

    fn push(&mut self, value: f32) {
        if self.len == MEDIAN_LEN {
            let oldest = self.ring.get(self.next).copied().unwrap_or(0.0);
            self.remove_sorted(oldest);
        }
        if let Some(slot) = self.ring.get_mut(self.next) {
            *slot = value;
        }
        self.next = if self.next + 1 == MEDIAN_LEN {
            0
        } else {
            self.next + 1
        };
        self.insert_sorted(value);
    }

    /// Removes one copy of `value` from `sorted[..len]` (it is there: it came from the ring).
    fn remove_sorted(&mut self, value: f32) {
        let live = self.sorted.get_mut(..self.len).unwrap_or(&mut []);
        if let Some(pos) = live.iter().position(|&v| v.to_bits() == value.to_bits()) {
            if let Some(tail) = live.get_mut(pos..) {
                tail.rotate_left(1);
            }
            self.len = self.len.saturating_sub(1);
        }
    }

    /// Inserts `value` into `sorted[..len]`, keeping it ascending.
    fn insert_sorted(&mut self, value: f32) {
        if self.len >= MEDIAN_LEN {
            return;
        }
        let live = self.sorted.get_mut(..=self.len).unwrap_or(&mut []);
        let pos = live
            .iter()
            .take(live.len().saturating_sub(1))
            .take_while(|&&v| v <= value)
            .count();
        if let Some(tail) = live.get_mut(pos..) {
            tail.rotate_right(1);
            if let Some(first) = tail.first_mut() {
                *first = value;
            }
        }
        self.len += 1;
    }

    /// Lower median (element (n−1)/2 of the sorted values); 0 when empty.
    fn median(&self) -> f32 {
        let mid = self.len.saturating_sub(1) / 2;
        if self.len == 0 {
            0.0
        } else {
            self.sorted.get(mid).copied().unwrap_or(0.0)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_median_matches_sorting() {
        let mut m = RunningMedian::new();
        let mut all = [0.0f32; 200];
        let mut x = 12345u32;
        for i in 0..all.len() {
            x = x.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            // Coarse values so that ties happen.
            let v = (x >> 27) as f32 * 0.5;
            all[i] = v;
            m.push(v);
            let lo = (i + 1).saturating_sub(MEDIAN_LEN);
            let mut w: [f32; MEDIAN_LEN] = [0.0; MEDIAN_LEN];
            let n = i + 1 - lo;
            w[..n].copy_from_slice(&all[lo..=i]);
            w[..n].sort_by(f32::total_cmp);
            assert_eq!(m.median(), w[(n - 1) / 2], "after {} pushes", i + 1);
        }
    }

    #[test]
    fn silence_has_no_onsets_and_a_click_has_one() {
        let mut d = OnsetDetector::new();
        let quiet = [-100.0f32; N_MELS];
        let loud = [-20.0f32; N_MELS];
        let mut flagged = [false; 40];
        for (k, f) in flagged.iter_mut().enumerate() {
            let frame = if (20..23).contains(&k) { &loud } else { &quiet };
            *f = d.push(frame).onset;
        }
        // The rise is at frame 20; the flag comes one frame later.
        let hits: usize = flagged.iter().filter(|&&f| f).count();
        assert_eq!(hits, 1);
        assert!(flagged[21]);
    }
}
