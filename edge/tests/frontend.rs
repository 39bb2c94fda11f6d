//! The streaming contract of `FrontEnd::push_hop`: timing, framing, robustness on hostile
//! input, and a golden hash of its output bits (the same hash must come out of the firmware).

mod common;

use avp_edge::mel::MelSpectrum;
use avp_edge::onset::ONSET_TIME_CORRECTION_US;
use avp_edge::quant::{dequantise, quantise};
use avp_edge::{Features, FrontEnd, FRAME_LEN, HOP_LEN, N_MELS};
use common::{fixture, fnv1a, read_wav, run_frontend};

fn test_signal(n: usize) -> Vec<i16> {
    let mut x = 1u32;
    (0..n)
        .map(|i| {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            let tone = 8000.0 * (i as f64 * 0.05).sin();
            (tone + f64::from((x >> 20) as i32 - 2048)) as i16
        })
        .collect()
}

#[test]
fn first_frame_after_the_fourth_hop() {
    let pcm = test_signal(HOP_LEN * 10);
    let mut fe = FrontEnd::new();
    for (j, hop) in pcm.chunks_exact(HOP_LEN).enumerate() {
        let out = fe.push_hop(hop.try_into().unwrap());
        if j < 3 {
            assert!(out.is_none(), "hop {j}");
        } else {
            let f = out.expect("a frame for every hop from the fourth on");
            let k = j - 3;
            assert_eq!(f.index as usize, k);
            assert_eq!(f.t_us, k as u64 * 10_000);
        }
    }
}

#[test]
fn frame_k_covers_samples_160k_to_160k_plus_512() {
    let pcm = test_signal(HOP_LEN * 12);
    let frames = run_frontend(&pcm);
    let mut spectrum = MelSpectrum::new();
    for (k, f) in frames.iter().enumerate() {
        let frame: &[i16; FRAME_LEN] = pcm[160 * k..160 * k + FRAME_LEN].try_into().unwrap();
        let mut expected = [0.0f32; N_MELS];
        spectrum.compute(frame, &mut expected);
        assert_eq!(f.mel_db, expected, "frame {k}");
        for (&q, &db) in f.mel_q.iter().zip(&f.mel_db) {
            assert_eq!(q, quantise(db));
            assert!((dequantise(q) - db).abs() <= 0.25 + 1e-4 || !(-96.0..=31.5).contains(&db));
        }
    }
}

#[test]
fn onset_time_is_flagged_frame_time_plus_correction() {
    let f = Features {
        index: 7,
        t_us: 70_000,
        mel_db: [0.0; N_MELS],
        mel_q: [0; N_MELS],
        onset_strength: 5.0,
        onset_strength_q: 1280,
        onset: true,
    };
    assert_eq!(
        f.onset_time_us(),
        Some((70_000 + ONSET_TIME_CORRECTION_US) as u64)
    );
    assert_eq!(Features { onset: false, ..f }.onset_time_us(), None);
}

/// Full-scale extremes, DC, Nyquist squares and silence: finite output, no panic.
#[test]
fn hostile_input_stays_finite() {
    let patterns: [fn(usize) -> i16; 5] = [
        |_| i16::MIN,
        |_| i16::MAX,
        |i| if i % 2 == 0 { i16::MIN } else { i16::MAX },
        |i| {
            if (i / 37) % 2 == 0 {
                i16::MIN
            } else {
                i16::MAX
            }
        },
        |_| 0,
    ];
    let mut fe = FrontEnd::new();
    for pattern in patterns {
        for h in 0..50 {
            let hop: [i16; HOP_LEN] = core::array::from_fn(|i| pattern(h * HOP_LEN + i));
            if let Some(f) = fe.push_hop(&hop) {
                assert!(
                    f.mel_db
                        .iter()
                        .all(|v| v.is_finite() && *v >= -100.0 && *v < 60.0),
                    "{:?}",
                    f.mel_db
                );
                assert!(f.onset_strength.is_finite() && f.onset_strength >= 0.0);
            }
        }
    }
}

/// Hash of every output bit for two fixture clips. Computed on x86_64; thumbv7em must give the
/// same value (plain IEEE f32, no FMA), which the firmware-under-QEMU test can check.
#[test]
fn golden_output_hash() {
    let mut bytes = Vec::new();
    for clip in ["mel/speech.wav", "mel/impacts.wav"] {
        for f in run_frontend(&read_wav(&fixture(clip))) {
            bytes.extend(f.index.to_le_bytes());
            bytes.extend(f.t_us.to_le_bytes());
            f.mel_db
                .iter()
                .for_each(|v| bytes.extend(v.to_bits().to_le_bytes()));
            bytes.extend(f.mel_q);
            bytes.extend(f.onset_strength.to_bits().to_le_bytes());
            bytes.push(u8::from(f.onset));
        }
    }
    let hash = fnv1a(bytes);
    println!("golden output hash: {hash:016x}");
    assert_eq!(
        hash, GOLDEN_HASH,
        "front-end output bits changed: {hash:016x}"
    );
}

const GOLDEN_HASH: u64 = 0x16c0_97f9_731f_434e;

#[test]
fn sizes() {
    println!(
        "size_of::<FrontEnd>() = {} bytes",
        core::mem::size_of::<FrontEnd>()
    );
    println!(
        "size_of::<Features>() = {} bytes",
        core::mem::size_of::<Features>()
    );
    assert!(core::mem::size_of::<FrontEnd>() < 8 * 1024);
}
