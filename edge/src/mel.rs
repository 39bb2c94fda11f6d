//! Log-Mel spectrum of one frame: periodic Hann window, 512-point real FFT, power spectrum,
//! 64 Slaney-normalised mel bands over 0–8000 Hz, and dB with a 1e-10 power floor.
//!
//! This matches `librosa.power_to_db(librosa.feature.melspectrogram(y, sr=16000, n_fft=512,
//! hop_length=160, window="hann", center=False, power=2, n_mels=64, fmin=0, fmax=8000,
//! htk=False, norm="slaney"), ref=1.0, amin=1e-10, top_db=None)` for `y = pcm / 32768`, in f32.
//!
//! Cost per frame, beyond the FFT: 512 multiplies for the window, 257 squared magnitudes,
//! 498 multiply-adds for the sparse filterbank and 64 logarithms (one per band, never per bin).

use crate::profile::{Stage, StageTimer};
use crate::tables::{MelBand, MEL_BANDS, MEL_WEIGHTS, WINDOW};
use crate::{FRAME_LEN, N_BINS, N_MELS};

/// Power floor before the logarithm (librosa's `amin`): bands below it read −100 dB.
pub const AMIN: f32 = 1e-10;

/// dB of [`AMIN`], the lowest value [`power_to_db`] returns.
pub const MIN_DB: f32 = -100.0;

/// Number of non-zero weights in the sparse mel filterbank (flash table size / 4 bytes).
pub const N_MEL_WEIGHTS: usize = crate::tables::N_WEIGHTS;

/// Working memory for one frame's log-Mel spectrum (the FFT runs in place).
#[derive(Clone)]
pub struct MelSpectrum {
    fft: [f32; FRAME_LEN],
    power: [f32; N_BINS],
}

impl Default for MelSpectrum {
    fn default() -> Self {
        Self::new()
    }
}

impl MelSpectrum {
    /// Zeroed working memory.
    pub const fn new() -> Self {
        Self {
            fft: [0.0; FRAME_LEN],
            power: [0.0; N_BINS],
        }
    }

    /// Log-Mel spectrum in dB of one frame of PCM samples (full scale = ±32768).
    pub fn compute(&mut self, frame: &[i16; FRAME_LEN], mel_db: &mut [f32; N_MELS]) {
        self.compute_timed(frame, mel_db, &mut ());
    }

    /// [`MelSpectrum::compute`], reporting the end of each stage to `timer`.
    pub fn compute_timed(
        &mut self,
        frame: &[i16; FRAME_LEN],
        mel_db: &mut [f32; N_MELS],
        timer: &mut impl StageTimer,
    ) {
        apply_window(frame, &mut self.fft);
        timer.end(Stage::Window);
        power_spectrum(&mut self.fft, &mut self.power);
        timer.end(Stage::Fft);
        mel_bands_db(&self.power, mel_db);
        timer.end(Stage::Mel);
    }

    /// The power spectrum of the last computed frame (bins 0..=256), for diagnostics.
    pub fn power(&self) -> &[f32; N_BINS] {
        &self.power
    }
}

/// Windows one frame: `out[n] = (frame[n] / 32768) * hann[n]`, with the 1/32768 folded into the
/// window table (a power of two, so the product is the same f32 either way).
pub fn apply_window(frame: &[i16; FRAME_LEN], out: &mut [f32; FRAME_LEN]) {
    for ((o, &s), &w) in out.iter_mut().zip(frame.iter()).zip(WINDOW.iter()) {
        *o = f32::from(s) * w;
    }
}

/// Runs the real FFT in place on `buf` and writes `|X[k]|²` for k = 0..=256 into `power`.
pub fn power_spectrum(buf: &mut [f32; FRAME_LEN], power: &mut [f32; N_BINS]) {
    let spectrum = microfft::real::rfft_512(buf);
    // microfft packs the (real) Nyquist coefficient into the imaginary part of the DC bin.
    let (dc, rest) = spectrum.split_at(1);
    let (dc_re, nyquist) = dc.first().map_or((0.0, 0.0), |c| (c.re, c.im));
    let (p_first, p_rest) = power.split_at_mut(1);
    if let Some(p) = p_first.first_mut() {
        *p = dc_re * dc_re;
    }
    let (p_mid, p_last) = p_rest.split_at_mut(N_BINS - 2);
    for (p, c) in p_mid.iter_mut().zip(rest.iter()) {
        *p = c.re * c.re + c.im * c.im;
    }
    if let Some(p) = p_last.first_mut() {
        *p = nyquist * nyquist;
    }
}

/// Sparse filterbank and dB: one multiply-add per non-zero weight, one log per band.
pub fn mel_bands_db(power: &[f32; N_BINS], mel_db: &mut [f32; N_MELS]) {
    for (out, band) in mel_db.iter_mut().zip(MEL_BANDS.iter()) {
        *out = power_to_db(band_power(power, band));
    }
}

/// Power of one mel band: the weighted sum of its FFT bins.
fn band_power(power: &[f32; N_BINS], band: &MelBand) -> f32 {
    let first = usize::from(band.first_bin);
    let offset = usize::from(band.offset);
    let len = usize::from(band.len);
    let bins = power.get(first..first + len).unwrap_or(&[]);
    let weights = MEL_WEIGHTS.get(offset..offset + len).unwrap_or(&[]);
    let mut acc = 0.0f32;
    for (&p, &w) in bins.iter().zip(weights.iter()) {
        acc += p * w;
    }
    acc
}

/// `10·log10(max(AMIN, power))`, from the float's exponent and a short series for the mantissa.
///
/// Absolute error below 1e-4 dB over the whole f32 range (see the `log_accuracy` test), far
/// inside the 0.5 dB budget, for ~15 operations and one division. NaN maps to [`MIN_DB`].
pub fn power_to_db(power: f32) -> f32 {
    // `>` is false for NaN, so NaN also takes the floor.
    let p = if power > AMIN { power } else { AMIN };
    let (exponent, ln_mantissa) = split_log(p);
    exponent * DB_PER_OCTAVE + ln_mantissa * DB_PER_NEPER
}

/// 10·log10(2): dB per power-of-two step.
const DB_PER_OCTAVE: f32 = 3.010_3;
/// 10 / ln(10): dB per neper of power.
const DB_PER_NEPER: f32 = 4.342_944_6;
const SQRT_2: f32 = core::f32::consts::SQRT_2;

/// Splits a positive normal `x` into `(e, ln m)` with `x = 2^e · m`, `m` in [√½, √2).
///
/// `ln m = 2·atanh(s)` with `s = (m − 1)/(m + 1)`, `|s| ≤ 0.172`; four terms of the atanh
/// series leave a truncation error of 3e-8 nepers.
fn split_log(x: f32) -> (f32, f32) {
    let bits = x.to_bits();
    let biased = ((bits >> 23) & 0xff) as i32;
    let mantissa = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    let (m, e) = if mantissa > SQRT_2 {
        (mantissa * 0.5, biased - 126)
    } else {
        (mantissa, biased - 127)
    };
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let series = 2.0 + s2 * (2.0 / 3.0 + s2 * (2.0 / 5.0 + s2 * (2.0 / 7.0)));
    (e as f32, s * series)
}

/// Weight of FFT bin `bin` in mel band `band` (0 outside the band or out of range): the dense
/// view of the sparse table, for tests and diagnostics.
pub fn filter_weight(band: usize, bin: usize) -> f32 {
    let Some(b) = MEL_BANDS.get(band) else {
        return 0.0;
    };
    let first = usize::from(b.first_bin);
    if bin < first || bin >= first + usize::from(b.len) {
        return 0.0;
    }
    MEL_WEIGHTS
        .get(usize::from(b.offset) + (bin - first))
        .copied()
        .unwrap_or(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fast log against f64 over the whole range the bands can take (and beyond).
    #[test]
    fn log_accuracy() {
        let mut max_err = 0.0f64;
        let mut x = 1e-10f64;
        while x < 1e12 {
            let p = x as f32;
            let exact = 10.0 * f64::from(p).log10();
            max_err = max_err.max((f64::from(power_to_db(p)) - exact).abs());
            x *= 1.000_37;
        }
        println!("power_to_db max abs error: {max_err:e} dB");
        assert!(max_err < 1e-4, "{max_err}");
    }

    #[test]
    fn log_floor_and_odd_inputs() {
        assert_eq!(power_to_db(0.0), MIN_DB);
        assert_eq!(power_to_db(-1.0), MIN_DB);
        assert_eq!(power_to_db(f32::NAN), MIN_DB);
        assert_eq!(power_to_db(1e-30), MIN_DB);
        assert!((power_to_db(AMIN) - MIN_DB).abs() < 1e-4);
        assert!(power_to_db(f32::INFINITY).is_finite() || power_to_db(f32::INFINITY).is_infinite());
        assert_eq!(power_to_db(1.0), 0.0);
    }
}
