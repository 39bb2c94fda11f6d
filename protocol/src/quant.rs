//! 8-bit log-Mel quantisation and 16-bit onset-strength encoding for the wire, their one
//! definition: the edge encodes with it (`avp_edge::quant` is this module), the host, the bench
//! and the models decode with it. The edge's [`crate::edge_link::DspConfig`] sends these
//! numbers in its hello, so a host dequantises what a different build sends.
//!
//! Mel values: `q = round((dB − FLOOR_DB) / STEP_DB)` clamped to 0..=255, so the codes span
//! [`FLOOR_DB`] = −96 dB (code 0) to [`CEIL_DB`] = +31.5 dB (code 255) in 0.5 dB steps.
//!
//! Why these numbers (measured with librosa on int16 input scaled to [-1, 1)):
//! - the loudest realistic inputs sit below the ceiling: a full-scale 50–440 Hz sine peaks at
//!   +24…+26 dB in its band, a full-scale 100 Hz square wave (hard clipping) at +28.0 dB;
//! - the floor is the 16-bit range: 1-LSB dither (the quietest non-silent input) averages
//!   −85 dB per band with a few bands dipping to the −100 dB power floor; only digital
//!   silence and such dips reach below −96 dB, and they read back as −96 dB;
//! - 0.5 dB steps keep the rounding error within ±0.25 dB (RMS 0.14 dB), and are exact binary
//!   fractions, so `dequantise` is exact.

/// dB value of code 0; lower values clamp to it.
pub const FLOOR_DB: f32 = -96.0;
/// dB per code step.
pub const STEP_DB: f32 = 0.5;
/// dB value of code 255; higher values clamp to it.
pub const CEIL_DB: f32 = FLOOR_DB + 255.0 * STEP_DB;

/// Onset-strength codes per dB: the u16 code is `round(strength · 256)`, a resolution of
/// 1/256 dB and a range of 0..=255.996 dB (the strength is a mean dB rise, so never above the
/// 131.5 dB span between the −100 dB floor and the loudest band).
pub const ONSET_STRENGTH_SCALE: f32 = 256.0;

/// Quantises a log-Mel value in dB to its 8-bit code (round half up, clamped; NaN gives 0).
pub fn quantise(db: f32) -> u8 {
    let steps = (db - FLOOR_DB) * (1.0 / STEP_DB) + 0.5;
    // Explicit comparisons (NaN fails both) are cheaper on the M4F than `f32::max`/`min`;
    // inside the range, truncating `steps` rounds half up.
    if steps >= 255.0 {
        255
    } else if steps > 0.0 {
        steps as u8
    } else {
        0
    }
}

/// The dB value a code stands for.
pub fn dequantise(q: u8) -> f32 {
    FLOOR_DB + f32::from(q) * STEP_DB
}

/// Encodes a non-negative onset strength (dB) as u16 (see [`ONSET_STRENGTH_SCALE`]).
pub fn onset_strength_to_u16(strength: f32) -> u16 {
    let code = strength * ONSET_STRENGTH_SCALE + 0.5;
    if code >= 65_535.0 {
        u16::MAX
    } else if code > 0.0 {
        code as u16
    } else {
        0
    }
}

/// Decodes an onset-strength code back to dB.
pub fn onset_strength_from_u16(code: u16) -> f32 {
    f32::from(code) * (1.0 / ONSET_STRENGTH_SCALE)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_cover_the_documented_range() {
        assert_eq!(quantise(FLOOR_DB), 0);
        assert_eq!(quantise(-100.0), 0);
        assert_eq!(quantise(CEIL_DB), 255);
        assert_eq!(quantise(1e9), 255);
        assert_eq!(quantise(f32::NAN), 0);
        assert_eq!(quantise(f32::NEG_INFINITY), 0);
        assert_eq!(CEIL_DB, 31.5);
        assert_eq!(dequantise(0), FLOOR_DB);
        assert_eq!(dequantise(255), CEIL_DB);
    }

    #[test]
    fn round_trip_error_is_half_a_step() {
        let mut db = FLOOR_DB;
        while db <= CEIL_DB {
            let err = (dequantise(quantise(db)) - db).abs();
            assert!(err <= STEP_DB / 2.0 + 1e-5, "{db}: {err}");
            db += 0.013;
        }
        for q in 0..=255u8 {
            assert_eq!(quantise(dequantise(q)), q);
        }
    }

    #[test]
    fn onset_strength_codes() {
        assert_eq!(onset_strength_to_u16(0.0), 0);
        assert_eq!(onset_strength_to_u16(-3.0), 0);
        assert_eq!(onset_strength_to_u16(f32::NAN), 0);
        assert_eq!(onset_strength_to_u16(1e9), u16::MAX);
        assert_eq!(onset_strength_to_u16(1.5), 384);
        assert_eq!(onset_strength_from_u16(384), 1.5);
        let s = 12.345f32;
        assert!(
            (onset_strength_from_u16(onset_strength_to_u16(s)) - s).abs()
                <= 0.5 / ONSET_STRENGTH_SCALE
        );
    }
}
