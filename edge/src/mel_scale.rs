//! The front end's mel scale, its one definition: Slaney's auditory-toolbox scale (librosa's
//! `hz_to_mel` / `mel_to_hz` with `htk = False`) over 0–[`F_MAX_HZ`] Hz in [`crate::N_MELS`]
//! bands.
//!
//! `build.rs` includes this file to generate the filterbank and the band centres
//! ([`crate::MEL_CENTRES_HZ`], there for every target); the functions need `ln`/`exp`, so the
//! library has them with feature `std` (for labelling spectrograms and analysing wire frames
//! in f64). This file must stay free of crate paths: the build script compiles it on its own.

/// Top of the mel range (Hz): the Nyquist frequency of 16 kHz.
pub const F_MAX_HZ: f64 = 8_000.0;

const F_SP: f64 = 200.0 / 3.0;
const MIN_LOG_HZ: f64 = 1000.0;
const MIN_LOG_MEL: f64 = MIN_LOG_HZ / F_SP;

fn logstep() -> f64 {
    6.4f64.ln() / 27.0
}

/// Slaney-scale mel of a frequency in Hz.
pub fn hz_to_mel(hz: f64) -> f64 {
    if hz >= MIN_LOG_HZ {
        MIN_LOG_MEL + (hz / MIN_LOG_HZ).ln() / logstep()
    } else {
        hz / F_SP
    }
}

/// Inverse of [`hz_to_mel`].
pub fn mel_to_hz(mel: f64) -> f64 {
    if mel >= MIN_LOG_MEL {
        MIN_LOG_HZ * (logstep() * (mel - MIN_LOG_MEL)).exp()
    } else {
        F_SP * mel
    }
}

/// The `n_mels + 2` band edges (Hz) evenly spaced in mel from 0 to [`F_MAX_HZ`] (numpy
/// `linspace` order of operations: `i * step + start`, last point set to `stop`). Band `k`
/// rises from edge `k`, peaks at edge `k + 1` (its centre) and falls to edge `k + 2`.
pub fn mel_edges_hz(n_mels: usize) -> impl Iterator<Item = f64> {
    let n = n_mels + 2;
    let (lo, hi) = (hz_to_mel(0.0), hz_to_mel(F_MAX_HZ));
    let step = (hi - lo) / (n - 1) as f64;
    (0..n)
        .map(move |i| if i == n - 1 { hi } else { i as f64 * step + lo })
        .map(mel_to_hz)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mel_scale_matches_librosa_points() {
        assert!((hz_to_mel(1000.0) - 15.0).abs() < 1e-12);
        assert!((mel_to_hz(hz_to_mel(3210.0)) - 3210.0).abs() < 1e-9);
        assert!((hz_to_mel(500.0) - 7.5).abs() < 1e-12);
    }

    #[test]
    fn generated_centres_are_the_peaks_of_the_bands() {
        let n = crate::N_MELS;
        let top = hz_to_mel(F_MAX_HZ);
        for (k, &hz) in crate::MEL_CENTRES_HZ.iter().enumerate() {
            // Evenly spaced in mel: centre k at (k + 1) / (n + 1) of the range.
            let want = mel_to_hz(top * (k as f64 + 1.0) / (n as f64 + 1.0));
            assert!((hz - want).abs() < 1e-9 * want, "{k}: {hz} vs {want}");
        }
        assert!(crate::mel_band_centre_hz(0) > 0.0 && crate::mel_band_centre_hz(63) < F_MAX_HZ);
        assert_eq!(
            crate::mel_band_centre_hz(1000),
            crate::MEL_CENTRES_HZ[n - 1]
        );
    }
}
