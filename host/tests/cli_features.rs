//! `avp features` and `avp onsets` as a user runs them: output format, the wire file, onset
//! times on audio with known impacts, and one-line errors with exit code 2 on bad input.

use std::path::Path;
use std::process::{Command, Output};

fn avp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_avp"))
        .args(args)
        .output()
        .expect("running avp")
}

/// Knocks (decaying noise bursts) at `times` in faint noise, written at 44.1 kHz stereo so
/// the downmix and resampler are on the path.
fn knocks_wav(path: &Path, times: &[f64]) {
    let rate = 44_100u32;
    let spec = hound::WavSpec {
        channels: 2,
        sample_rate: rate,
        bits_per_sample: 16,
        sample_format: hound::SampleFormat::Int,
    };
    let mut w = hound::WavWriter::create(path, spec).unwrap();
    let mut seed = 12345u32;
    let mut noise = || {
        seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        (seed >> 8) as f64 / (1u32 << 24) as f64 * 2.0 - 1.0
    };
    for i in 0..(rate as usize * 4) {
        let t = i as f64 / f64::from(rate);
        let mut x = 0.002 * noise();
        for &t0 in times {
            if t >= t0 && t < t0 + 0.08 {
                x += 0.5 * noise() * (-(t - t0) / 0.01).exp();
            }
        }
        let s = (x * 32767.0).clamp(-32768.0, 32767.0) as i16;
        w.write_sample(s).unwrap();
        w.write_sample(s).unwrap();
    }
    w.finalize().unwrap();
}

#[test]
fn features_csv_has_the_documented_header_and_one_row_per_hop() {
    let dir = tempfile::tempdir().unwrap();
    let wav = dir.path().join("knocks.wav");
    let wire = dir.path().join("wire.bin");
    knocks_wav(&wav, &[1.0, 2.0]);
    let out = avp(&[
        "features",
        wav.to_str().unwrap(),
        "--wire",
        wire.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let csv = String::from_utf8(out.stdout).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header.len(), 67);
    assert_eq!(&header[..4], &["t", "onset_strength", "onset", "mel_0"]);
    assert_eq!(header[66], "mel_63");
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(
        rows.len(),
        4 * 16_000 / 160 - 3,
        "frame k completes with hop k + 3"
    );
    for (k, row) in rows.iter().enumerate() {
        assert!((row[0] - k as f64 * 0.01).abs() < 1e-9, "t of row {k}");
        for &db in &row[3..] {
            let steps = (db + 96.0) / 0.5;
            assert!(
                (steps - steps.round()).abs() < 1e-9 && (-96.0..=31.5).contains(&db),
                "{db} is a wire value"
            );
        }
    }
    assert_eq!(
        rows.iter().filter(|r| r[2] == 1.0).count(),
        2,
        "two knocks, two onset flags"
    );
    let bytes = std::fs::read(&wire).unwrap();
    assert_eq!(
        bytes.iter().filter(|&&b| b == 0).count(),
        rows.len() + 1 + 4,
        "frames, the hello, a heartbeat per second"
    );
}

#[test]
fn onsets_are_found_where_the_knocks_are() {
    let dir = tempfile::tempdir().unwrap();
    let wav = dir.path().join("knocks.wav");
    let truth = [0.5, 1.25, 2.0, 2.9, 3.4];
    knocks_wav(&wav, &truth);
    let out = avp(&["onsets", wav.to_str().unwrap()]);
    assert!(out.status.success());
    let found: Vec<f64> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| l.parse().unwrap())
        .collect();
    assert_eq!(found.len(), truth.len(), "{found:?}");
    for (f, t) in found.iter().zip(truth) {
        assert!((f - t).abs() < 0.015, "onset at {f} s, knock at {t} s");
    }
}

#[test]
fn bad_input_is_one_line_and_exit_code_2() {
    let dir = tempfile::tempdir().unwrap();
    let text = dir.path().join("notes.wav");
    std::fs::write(&text, "not a wav").unwrap();
    let good = dir.path().join("good.wav");
    knocks_wav(&good, &[1.0]);
    let cut = dir.path().join("cut.wav");
    let bytes = std::fs::read(&good).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() / 3 + 1]).unwrap();
    let missing = dir.path().join("missing.wav");
    let unwritable = dir.path().join("no/such/dir/out.bin");
    for args in [
        vec!["features", missing.to_str().unwrap()],
        vec!["onsets", text.to_str().unwrap()],
        vec!["features", cut.to_str().unwrap()],
        vec![
            "features",
            good.to_str().unwrap(),
            "--wire",
            unwritable.to_str().unwrap(),
        ],
        vec!["features"],
        vec!["no-such-command"],
    ] {
        let out = avp(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(out.stdout.is_empty(), "{args:?} printed to stdout");
        if args.len() > 1 && args[0] != "no-such-command" {
            assert_eq!(
                stderr.trim_end().lines().count(),
                1,
                "{args:?}: one line, got {stderr}"
            );
            assert!(stderr.starts_with("avp: "), "{stderr}");
        }
    }
    assert!(avp(&["features", "--help"]).status.success());
}
