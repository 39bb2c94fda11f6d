//! The float front end against librosa (committed references made by
//! `fixtures/make_fixtures.py`): per-clip RMS error of the log-Mel dB values before
//! quantisation, and the filterbank table against librosa's `filters.mel`.

mod common;

use avp_edge::mel::filter_weight;
use avp_edge::{N_BINS, N_MELS};
use common::{fixture, read_npy_f32, read_wav, run_frontend};

/// The requirement: per-clip RMS error at most 0.5 dB.
const MAX_RMS_DB: f64 = 0.5;
/// What we actually expect away from the 1e-10 power floor.
const EXPECTED_RMS_DB: f64 = 0.05;

#[test]
fn log_mel_matches_librosa_per_clip() {
    let mut names: Vec<String> = std::fs::read_dir(fixture("mel"))
        .unwrap()
        .filter_map(|e| {
            let p = e.unwrap().path();
            (p.extension()? == "wav").then(|| p.file_stem().unwrap().to_string_lossy().into_owned())
        })
        .collect();
    names.sort();
    assert!(names.len() >= 10, "mel fixtures missing: {names:?}");
    println!(
        "{:<20} {:>6} {:>10} {:>10} {:>10}",
        "clip", "frames", "rms dB", "max dB", "at floor"
    );
    let mut failures = Vec::new();
    for name in &names {
        let pcm = read_wav(&fixture(&format!("mel/{name}.wav")));
        let (shape, reference) = read_npy_f32(&fixture(&format!("mel/{name}.npy")));
        assert_eq!(shape[1], N_MELS);
        let ours = run_frontend(&pcm);
        // librosa also frames a trailing partial hop; we emit a frame only for whole hops.
        let frames = ours.len().min(shape[0]);
        assert!(
            frames + 1 >= shape[0],
            "{name}: {} frames vs librosa {}",
            ours.len(),
            shape[0]
        );
        let (mut sum_sq, mut max_err, mut floor_hits) = (0.0f64, 0.0f64, 0usize);
        for (k, f) in ours.iter().take(frames).enumerate() {
            for (m, &db) in f.mel_db.iter().enumerate() {
                let r = f64::from(reference[k * N_MELS + m]);
                let e = f64::from(db) - r;
                sum_sq += e * e;
                max_err = max_err.max(e.abs());
                floor_hits += usize::from(r <= -99.999);
            }
        }
        let rms = (sum_sq / (frames * N_MELS) as f64).sqrt();
        println!("{name:<20} {frames:>6} {rms:>10.6} {max_err:>10.6} {floor_hits:>10}");
        if rms > MAX_RMS_DB {
            failures.push(format!("{name}: rms {rms} dB"));
        }
        if floor_hits == 0 && rms > EXPECTED_RMS_DB {
            failures.push(format!(
                "{name}: rms {rms} dB above the expected {EXPECTED_RMS_DB}"
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:?}");
}

#[test]
fn filterbank_matches_librosa() {
    let (shape, basis) = read_npy_f32(&fixture("mel_basis.npy"));
    assert_eq!(shape, vec![N_MELS, N_BINS]);
    let mut max_rel = 0.0f64;
    let mut exact = 0usize;
    for band in 0..N_MELS {
        for bin in 0..N_BINS {
            let theirs = basis[band * N_BINS + bin];
            let ours = filter_weight(band, bin);
            assert_eq!(
                ours == 0.0,
                theirs == 0.0,
                "support differs at band {band} bin {bin}"
            );
            if theirs != 0.0 {
                exact += usize::from(ours.to_bits() == theirs.to_bits());
                max_rel = max_rel.max(f64::from((ours - theirs).abs() / theirs));
            }
        }
    }
    let nnz = basis.iter().filter(|&&w| w != 0.0).count();
    println!(
        "filterbank: {exact}/{nnz} weights bit-identical, max relative difference {max_rel:e}"
    );
    assert!(max_rel < 1e-6, "max relative difference {max_rel}");
}
