//! Prints the onset times (s) that the front end detects in a 16 kHz mono int16 WAV file,
//! one per line, e.g. `cargo run -p avp-edge --example onsets -- assets/demo_impacts.wav`.

use std::process::ExitCode;

use avp_edge::{FrontEnd, HOP_LEN};

fn main() -> ExitCode {
    let Some(path) = std::env::args().nth(1) else {
        eprintln!("usage: onsets IN.wav");
        return ExitCode::from(2);
    };
    let mut reader = match hound::WavReader::open(&path) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("onsets: {path}: {e}");
            return ExitCode::from(2);
        }
    };
    let spec = reader.spec();
    if (spec.sample_rate, spec.channels, spec.bits_per_sample) != (16_000, 1, 16) {
        eprintln!("onsets: {path}: need 16 kHz mono 16-bit PCM");
        return ExitCode::from(2);
    }
    let pcm: Result<Vec<i16>, _> = reader.samples::<i16>().collect();
    let pcm = match pcm {
        Ok(p) => p,
        Err(e) => {
            eprintln!("onsets: {path}: {e}");
            return ExitCode::from(1);
        }
    };
    let mut fe = FrontEnd::new();
    for hop in pcm.chunks_exact(HOP_LEN) {
        let hop: &[i16; HOP_LEN] = hop.try_into().expect("chunks_exact yields whole hops");
        if let Some(t) = fe.push_hop(hop).and_then(|f| f.onset_time_us()) {
            println!("{:.3}", t as f64 * 1e-6);
        }
    }
    ExitCode::SUCCESS
}
