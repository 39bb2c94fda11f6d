//! `avp features` and `avp onsets`: the edge front end over a WAV file, through the exact
//! path the MCU and the host use (firmware core → protocol frames → wire bytes → host
//! session), so what they print is what the host would receive live.

use crate::audio_file::load_pcm16k;
use crate::edge_link::{EdgeEvent, EdgeSession, FrameRecord};
use crate::BadInput;
use anyhow::Context;
use avp_edge::firmware::{stream_recording, BoardInfo};
use avp_protocol::edge_link::CostUnit;
use std::io::Write;
use std::path::{Path, PathBuf};

/// `avp features IN.wav [--wire OUT.bin]`
#[derive(Debug, clap::Args)]
pub struct FeaturesArgs {
    /// Input WAV (any sample rate, channel count or bit depth).
    pub input: PathBuf,
    /// Also write the raw byte stream the MCU would send for this audio.
    #[arg(long, value_name = "OUT.bin")]
    pub wire: Option<PathBuf>,
}

/// `avp onsets IN.wav`
#[derive(Debug, clap::Args)]
pub struct OnsetsArgs {
    /// Input WAV (any sample rate, channel count or bit depth).
    pub input: PathBuf,
}

const OFFLINE_BOARD: BoardInfo = BoardInfo {
    board: "host-offline",
    cost_unit: CostUnit::Cycles,
};

/// The wire bytes for a WAV file.
pub fn wire_for_file(input: &Path) -> anyhow::Result<Vec<u8>> {
    let pcm = load_pcm16k(input).map_err(BadInput::from_error)?;
    let mut wire = Vec::new();
    stream_recording(OFFLINE_BOARD, &pcm, |frame| wire.extend_from_slice(frame));
    Ok(wire)
}

/// Decodes wire bytes into feature frames, failing on anything a clean stream never holds.
pub fn frames_from_wire(wire: &[u8]) -> anyhow::Result<Vec<FrameRecord>> {
    let mut session = EdgeSession::new();
    let mut frames = Vec::new();
    session.feed(wire, |event| {
        if let EdgeEvent::Frame(frame) = event {
            frames.push(frame);
        }
    });
    let counters = session.counters();
    anyhow::ensure!(
        counters.decode.frames_ok as usize >= frames.len() && counters.seq.lost == 0,
        "the offline stream lost frames: {counters:?}"
    );
    Ok(frames)
}

/// Runs `avp features`.
pub fn run_features(args: &FeaturesArgs, out: &mut impl Write) -> anyhow::Result<()> {
    let wire = wire_for_file(&args.input)?;
    if let Some(path) = &args.wire {
        std::fs::write(path, &wire)
            .map_err(|e| BadInput::msg(format!("cannot write {}: {e}", path.display())))?;
    }
    write_csv(&frames_from_wire(&wire)?, out).context("writing the CSV")
}

/// Runs `avp onsets`.
pub fn run_onsets(args: &OnsetsArgs, out: &mut impl Write) -> anyhow::Result<()> {
    let frames = frames_from_wire(&wire_for_file(&args.input)?)?;
    for t_us in frames.iter().filter_map(|f| f.onset_us) {
        writeln!(out, "{:.3}", t_us as f64 * 1e-6)?;
    }
    Ok(())
}

fn write_csv(frames: &[FrameRecord], out: &mut impl Write) -> std::io::Result<()> {
    let mut header = String::from("t,onset_strength,onset");
    for m in 0..avp_protocol::N_MELS {
        header.push_str(&format!(",mel_{m}"));
    }
    writeln!(out, "{header}")?;
    let mut line = String::new();
    for f in frames {
        line.clear();
        line.push_str(&format!(
            "{},{},{}",
            f.t_edge_us as f64 * 1e-6,
            f.onset_strength,
            u8::from(f.onset_us.is_some())
        ));
        for db in f.mel_db {
            line.push_str(&format!(",{db}"));
        }
        writeln!(out, "{line}")?;
    }
    Ok(())
}
