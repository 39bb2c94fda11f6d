//! Sound sources of the simulated workspace, synthesised sample by sample at 16 kHz: filters,
//! the quarter-wave resonance of an air column, transients (splashes, clicks, bumps) and room
//! noise. Every source draws from its own [`SimRng`] stream, so audio is deterministic for a seed.

use std::f32::consts::TAU;

use crate::sim::rng::SimRng;

// The edge's mel scale (its one definition is `avp_edge::mel_scale`).
pub use avp_edge::mel_band_centre_hz;
pub use avp_edge::mel_scale::{hz_to_mel, mel_to_hz};

/// Audio sample rate (Hz), the edge front end's.
pub const SAMPLE_RATE: f32 = avp_edge::SAMPLE_RATE_HZ as f32;
/// Speed of sound in air at 20 °C (m/s).
pub const SPEED_OF_SOUND: f64 = 343.0;
/// End correction of an unflanged open end, in radii.
pub const END_CORRECTION: f64 = 0.61;

/// Fundamental of a quarter-wave tube: an air column of height `air_column_m` closed by the
/// liquid surface and open at a rim of radius `radius_m`, f = c / (4 (L + 0.61 r)).
pub fn quarter_wave_hz(air_column_m: f64, radius_m: f64) -> f64 {
    SPEED_OF_SOUND / (4.0 * (air_column_m.max(0.0) + END_CORRECTION * radius_m))
}

/// The air column whose quarter-wave fundamental is `f_hz` (inverse of [`quarter_wave_hz`]).
pub fn air_column_for_hz(f_hz: f64, radius_m: f64) -> f64 {
    SPEED_OF_SOUND / (4.0 * f_hz) - END_CORRECTION * radius_m
}

/// A biquad filter (transposed direct form II).
#[derive(Debug, Clone, Copy, Default)]
pub struct Biquad {
    b0: f32,
    b1: f32,
    b2: f32,
    a1: f32,
    a2: f32,
    z1: f32,
    z2: f32,
}

impl Biquad {
    /// A band-pass with 0 dB peak gain at `f_hz` and quality `q` (RBJ cookbook).
    pub fn bandpass(f_hz: f32, q: f32) -> Self {
        let mut b = Self::default();
        b.set_bandpass(f_hz, q);
        b
    }

    /// Retunes the band-pass, keeping the filter state (smooth sweeps).
    pub fn set_bandpass(&mut self, f_hz: f32, q: f32) {
        let f = f_hz.clamp(20.0, 0.45 * SAMPLE_RATE);
        let w = TAU * f / SAMPLE_RATE;
        let alpha = w.sin() / (2.0 * q.max(0.1));
        let a0 = 1.0 + alpha;
        self.b0 = alpha / a0;
        self.b1 = 0.0;
        self.b2 = -alpha / a0;
        self.a1 = -2.0 * w.cos() / a0;
        self.a2 = (1.0 - alpha) / a0;
    }

    /// A first-order-like high-pass (second-order RBJ, Q = 0.707).
    pub fn highpass(f_hz: f32) -> Self {
        let w = TAU * f_hz / SAMPLE_RATE;
        let alpha = w.sin() / (2.0 * std::f32::consts::FRAC_1_SQRT_2);
        let c = w.cos();
        let a0 = 1.0 + alpha;
        Self {
            b0: (1.0 + c) / 2.0 / a0,
            b1: -(1.0 + c) / a0,
            b2: (1.0 + c) / 2.0 / a0,
            a1: -2.0 * c / a0,
            a2: (1.0 - alpha) / a0,
            z1: 0.0,
            z2: 0.0,
        }
    }

    /// Filters one sample.
    #[inline]
    pub fn process(&mut self, x: f32) -> f32 {
        let y = self.b0 * x + self.z1;
        self.z1 = self.b1 * x - self.a1 * y + self.z2;
        self.z2 = self.b2 * x - self.a2 * y;
        y
    }
}

/// A one-pole low-pass (for pink-ish noise and envelopes).
#[derive(Debug, Clone, Copy)]
pub struct OnePole {
    a: f32,
    y: f32,
}

impl OnePole {
    /// Cut-off `f_hz`.
    pub fn new(f_hz: f32) -> Self {
        Self {
            a: (-TAU * f_hz / SAMPLE_RATE).exp(),
            y: 0.0,
        }
    }

    /// Filters one sample.
    #[inline]
    pub fn process(&mut self, x: f32) -> f32 {
        self.y = x + self.a * (self.y - x);
        self.y
    }
}

/// A struck mode: a damped sinusoid at `f_hz` that decays by 60 dB in `t60_s`.
#[derive(Debug, Clone, Copy)]
pub struct Mode {
    re: f32,
    im: f32,
    cos: f32,
    sin: f32,
    decay: f32,
}

impl Mode {
    /// A silent mode.
    pub fn new(f_hz: f32, t60_s: f32) -> Self {
        let w = TAU * f_hz / SAMPLE_RATE;
        let decay = (-6.9078 / (t60_s.max(1e-4) * SAMPLE_RATE)).exp();
        Self {
            re: 0.0,
            im: 0.0,
            cos: w.cos(),
            sin: w.sin(),
            decay,
        }
    }

    /// Strikes the mode with amplitude `a` (adds to what still rings).
    pub fn strike(&mut self, a: f32) {
        self.im += a;
    }

    /// The next sample.
    #[inline]
    pub fn sample(&mut self) -> f32 {
        let (re, im) = (self.re, self.im);
        self.re = self.decay * (re * self.cos - im * self.sin);
        self.im = self.decay * (re * self.sin + im * self.cos);
        self.im
    }
}

/// Noise bursts with exponential decay through a band-pass (splashes, scrapes, bumps).
#[derive(Debug, Clone)]
pub struct Bursts {
    env: f32,
    decay: f32,
    filter: Biquad,
    rng: SimRng,
}

impl Bursts {
    /// A silent burst source.
    pub fn new(rng: SimRng) -> Self {
        Self {
            env: 0.0,
            decay: 0.0,
            filter: Biquad::bandpass(1000.0, 1.0),
            rng,
        }
    }

    /// Starts a burst of amplitude `a` at `f_hz` (band quality `q`) decaying with `tau_s`.
    pub fn trigger(&mut self, a: f32, f_hz: f32, q: f32, tau_s: f32) {
        self.env = self.env.max(a);
        self.decay = (-1.0 / (tau_s.max(1e-4) * SAMPLE_RATE)).exp();
        self.filter.set_bandpass(f_hz, q);
    }

    /// The next sample.
    #[inline]
    pub fn sample(&mut self) -> f32 {
        if self.env < 1e-6 {
            return 0.0;
        }
        let x = self.rng.white() * self.env;
        self.env *= self.decay;
        self.filter.process(x)
    }
}

/// The room: pink-ish air-conditioning noise, mains hum and rare distant knocks.
#[derive(Debug, Clone)]
pub struct Room {
    level: f32,
    lp: OnePole,
    hum_phase: f32,
    knock: Bursts,
    rng: SimRng,
}

impl Room {
    /// Room noise at `level` (RMS, full scale 1), drawn from `rng`.
    pub fn new(level: f32, rng: SimRng) -> Self {
        let knock_rng = SimRng::new(rng.clone().next_u64() ^ 0x6b6e_6f63);
        Self {
            level,
            lp: OnePole::new(400.0),
            hum_phase: 0.0,
            knock: Bursts::new(knock_rng),
            rng,
        }
    }

    /// The next sample.
    #[inline]
    pub fn sample(&mut self) -> f32 {
        let w = self.rng.white();
        if self.rng.next_u64().is_multiple_of(48_000) {
            // About one distant knock every 3 s: a distractor for onset detection.
            let a = 0.02 + 0.05 * self.rng.white().abs();
            let f = 300.0 + 1500.0 * self.rng.white().abs();
            self.knock.trigger(a, f, 2.0, 0.02);
        }
        self.hum_phase = (self.hum_phase + TAU * 50.0 / SAMPLE_RATE) % TAU;
        let pink = self.lp.process(w) * 3.0 + 0.3 * w;
        self.level * (pink + 0.3 * self.hum_phase.sin()) + self.knock.sample()
    }
}

/// Converts a float sample (full scale ±1) to i16 with clipping.
#[inline]
pub fn to_i16(x: f32) -> i16 {
    (x * 32767.0).round().clamp(-32768.0, 32767.0) as i16
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quarter_wave_numbers() {
        // 10 cm column in a 3.6 cm radius cup: 343 / (4 · 0.12196) ≈ 703 Hz.
        let f = quarter_wave_hz(0.10, 0.036);
        assert!((f - 703.1).abs() < 0.5, "{f}");
        assert!((air_column_for_hz(f, 0.036) - 0.10).abs() < 1e-12);
        assert!(quarter_wave_hz(0.02, 0.036) > quarter_wave_hz(0.05, 0.036));
    }

    #[test]
    fn bandpass_peaks_at_centre() {
        let rms = |f: f32| {
            let mut b = Biquad::bandpass(2000.0, 10.0);
            let mut s = 0.0;
            for i in 0..16_000 {
                let y = b.process((TAU * f * i as f32 / SAMPLE_RATE).sin());
                if i > 4000 {
                    s += y * y;
                }
            }
            s
        };
        assert!(rms(2000.0) > 10.0 * rms(1000.0));
    }
}
