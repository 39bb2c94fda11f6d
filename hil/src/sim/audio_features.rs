//! What a controller can read from the wire frames alone: band levels, the air-column resonance
//! (the most prominent spectral peak), and sharp high-frequency transients (a latch's click).

use avp_edge::quant::dequantise;
use avp_edge::N_MELS;

use crate::sim::acoustics::{hz_to_mel, mel_band_centre_hz, mel_to_hz};

/// Frames averaged in dB (dequantised codes).
pub fn mean_db(frames: &[[u8; N_MELS]]) -> [f32; N_MELS] {
    let mut out = [0.0f32; N_MELS];
    if frames.is_empty() {
        return out;
    }
    for f in frames {
        for (o, &q) in out.iter_mut().zip(f.iter()) {
            *o += dequantise(q);
        }
    }
    let n = frames.len() as f32;
    out.iter_mut().for_each(|o| *o /= n);
    out
}

/// Bands whose centre lies in [lo_hz, hi_hz].
pub fn bands_between(lo_hz: f64, hi_hz: f64) -> std::ops::Range<usize> {
    let first = (0..N_MELS)
        .find(|&k| mel_band_centre_hz(k) >= lo_hz)
        .unwrap_or(N_MELS);
    let last = (0..N_MELS)
        .rev()
        .find(|&k| mel_band_centre_hz(k) <= hi_hz)
        .map_or(first, |k| k + 1);
    first..last.max(first)
}

/// Mean level (dB) of the bands between `lo_hz` and `hi_hz`.
pub fn band_level_db(spectrum: &[f32; N_MELS], lo_hz: f64, hi_hz: f64) -> f32 {
    let r = bands_between(lo_hz, hi_hz);
    if r.is_empty() {
        return f32::NEG_INFINITY;
    }
    let n = r.len() as f32;
    spectrum[r].iter().sum::<f32>() / n
}

/// The resonance: the band between `lo_hz` and `hi_hz` that stands out most above its
/// neighbourhood (level minus the mean of the bands 3–6 away on both sides), refined by
/// parabolic interpolation on the mel axis. Returns (frequency in Hz, prominence in dB), or
/// `None` when nothing stands out by `min_prominence_db`.
pub fn resonance(
    spectrum: &[f32; N_MELS],
    lo_hz: f64,
    hi_hz: f64,
    min_prominence_db: f32,
) -> Option<(f64, f32)> {
    let prominence = |k: usize| -> f32 {
        let side: Vec<f32> = (3..=6)
            .flat_map(|d| [k.checked_sub(d), (k + d < N_MELS).then_some(k + d)])
            .flatten()
            .map(|j| spectrum[j])
            .collect();
        if side.is_empty() {
            return f32::NEG_INFINITY;
        }
        spectrum[k] - side.iter().sum::<f32>() / side.len() as f32
    };
    let range = bands_between(lo_hz, hi_hz);
    let (best, p) = range
        .clone()
        .map(|k| (k, prominence(k)))
        .max_by(|a, b| a.1.total_cmp(&b.1))?;
    if p < min_prominence_db {
        return None;
    }
    // Parabolic refinement on the levels of the neighbours.
    let frac = if best > 0 && best + 1 < N_MELS {
        let (a, b, c) = (spectrum[best - 1], spectrum[best], spectrum[best + 1]);
        let den = a - 2.0 * b + c;
        if den.abs() > 1e-6 {
            (0.5 * (a - c) / den).clamp(-0.5, 0.5) as f64
        } else {
            0.0
        }
    } else {
        0.0
    };
    let top = hz_to_mel(avp_edge::mel_scale::F_MAX_HZ);
    let mel = top * (best as f64 + frac + 1.0) / (N_MELS as f64 + 1.0);
    Some((mel_to_hz(mel), p))
}

/// A sharp broadband transient in frame `j` of `frames`: the mean rise (dB) of the bands above
/// `above_hz` relative to the frame before.
pub fn high_band_rise_db(frames: &[[u8; N_MELS]], j: usize, above_hz: f64) -> f32 {
    band_rise_db(frames, j, above_hz, 8000.0)
}

/// The mean rise (dB) of the bands between `lo_hz` and `hi_hz` in frame `j` of `frames`
/// relative to the frame before.
pub fn band_rise_db(frames: &[[u8; N_MELS]], j: usize, lo_hz: f64, hi_hz: f64) -> f32 {
    if j == 0 || j >= frames.len() {
        return 0.0;
    }
    let r = bands_between(lo_hz, hi_hz);
    let n = r.len().max(1) as f32;
    r.map(|k| dequantise(frames[j][k]) - dequantise(frames[j - 1][k]))
        .sum::<f32>()
        / n
}

/// The fundamental of a quarter-wave resonance: the most prominent peak, or a peak at a third of
/// its frequency when there is one (a closed–open tube has odd harmonics, and the third can stand
/// out more than the fundamental in the narrower low mel bands).
pub fn quarter_wave_fundamental(
    spectrum: &[f32; N_MELS],
    lo_hz: f64,
    hi_hz: f64,
    min_prominence_db: f32,
) -> Option<f64> {
    let (f, _) = resonance(spectrum, lo_hz, hi_hz, min_prominence_db)?;
    let sub = resonance(spectrum, f / 3.0 * 0.88, f / 3.0 * 1.12, 3.0).map(|(s, _)| s);
    Some(sub.unwrap_or(f))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_a_peak() {
        let mut s = [-60.0f32; N_MELS];
        let k = bands_between(1500.0, 8000.0).start;
        s[k] = -30.0;
        s[k + 1] = -40.0;
        let (f, p) = resonance(&s, 400.0, 4000.0, 6.0).unwrap();
        assert!(
            f > mel_band_centre_hz(k) * 0.97 && f < mel_band_centre_hz(k + 1),
            "{f}"
        );
        assert!(p > 20.0);
        assert!(resonance(&[-60.0; N_MELS], 400.0, 4000.0, 6.0).is_none());
    }
}
