//! The edge front end's mel scale in f64 (Slaney, librosa's `htk = false`; 64 bands over
//! 0–8000 Hz): for labelling spectrogram axes and for analyses of the wire frames. The edge
//! itself uses tables generated from the same formulas (`edge/build.rs`).

/// Slaney-scale mel of a frequency (librosa's `hz_to_mel`, htk = false).
pub fn hz_to_mel(f: f64) -> f64 {
    let (f_sp, min_log_hz) = (200.0 / 3.0, 1000.0);
    let logstep = 6.4f64.ln() / 27.0;
    if f < min_log_hz {
        f / f_sp
    } else {
        min_log_hz / f_sp + (f / min_log_hz).ln() / logstep
    }
}

/// Inverse of [`hz_to_mel`].
pub fn mel_to_hz(m: f64) -> f64 {
    let (f_sp, min_log_hz) = (200.0 / 3.0, 1000.0);
    let min_log_mel = min_log_hz / f_sp;
    let logstep = 6.4f64.ln() / 27.0;
    if m < min_log_mel {
        m * f_sp
    } else {
        min_log_hz * ((m - min_log_mel) * logstep).exp()
    }
}

/// Centre frequency (Hz) of mel band `k` of the edge front end (64 Slaney bands, 0–8000 Hz).
pub fn mel_band_centre_hz(k: usize) -> f64 {
    let n = avp_edge::N_MELS as f64;
    let top = hz_to_mel(8000.0);
    mel_to_hz(top * (k as f64 + 1.0) / (n + 1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mel_scale_matches_librosa_points() {
        assert!((hz_to_mel(1000.0) - 15.0).abs() < 1e-12);
        assert!((mel_to_hz(hz_to_mel(3210.0)) - 3210.0).abs() < 1e-9);
        assert!(mel_band_centre_hz(0) > 0.0 && mel_band_centre_hz(63) < 8000.0);
    }
}
