//! `avp-hil mcu`: the emulated MCU behind a serial device node.

use anyhow::Context;
use avp_emulators::faults::FaultSpec;
use avp_emulators::mcu::harness::{Harness, HarnessError, HarnessOptions, HarnessReport, Pace};
use avp_emulators::mcu::qemu::{default_firmware, QemuError};
use avp_host::audio_file::load_pcm16k;
use avp_host::BadInput;
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// `avp-hil mcu --wav FILE [--qemu] [--realtime|--fast] [--loop] [--faults SPEC] [--link PATH]`
#[derive(Debug, clap::Args)]
pub struct McuArgs {
    /// The audio the emulated microphone plays (any WAV; resampled to 16 kHz mono).
    #[arg(long, value_name = "FILE")]
    pub wav: PathBuf,
    /// Run the real firmware ELF under qemu-system-arm (mps2-an386) instead of in process.
    #[arg(long)]
    pub qemu: bool,
    /// Firmware ELF for --qemu (default: the one `cargo xtask firmware` builds).
    #[arg(long, value_name = "ELF")]
    pub firmware: Option<PathBuf>,
    /// Count instructions (QEMU -icount): heartbeat costs become instructions per hop.
    #[arg(long, requires = "qemu")]
    pub icount: bool,
    /// Play the audio at real-time pace, 10 ms per hop (the default).
    #[arg(long, conflicts_with = "fast")]
    pub realtime: bool,
    /// Play the audio as fast as the firmware takes it.
    #[arg(long)]
    pub fast: bool,
    /// Repeat the audio forever.
    #[arg(long = "loop")]
    pub looping: bool,
    /// Faults between MCU and host, e.g. `ber=1e-4,garbage=2s:64,unplug=10s:300ms,drift=50`.
    #[arg(long, value_name = "SPEC", default_value = "")]
    pub faults: String,
    /// Create a symlink to the device node here (stable across unplug/replug).
    #[arg(long, value_name = "PATH")]
    pub link: Option<PathBuf>,
    /// Print the final report as JSON.
    #[arg(long)]
    pub json: bool,
}

impl McuArgs {
    /// Harness options from the arguments (bad input is reported as such).
    pub fn options(&self) -> anyhow::Result<HarnessOptions> {
        let faults: FaultSpec = self.faults.parse().map_err(BadInput::from_error)?;
        if faults.unplug.is_some() && self.link.is_none() {
            return Err(BadInput::msg(
                "unplug faults need --link PATH: the pty changes on every replug",
            ));
        }
        if faults.rename && self.link.is_none() {
            return Err(BadInput::msg(
                "rename faults need --link PATH: it is the name that changes",
            ));
        }
        if faults.reboot.is_some() && self.qemu {
            return Err(BadInput::msg(
                "reboot faults need the in-process MCU (not --qemu)",
            ));
        }
        let pcm = load_pcm16k(&self.wav).map_err(BadInput::from_error)?;
        Ok(HarnessOptions {
            pcm,
            qemu: self.qemu,
            firmware: self.firmware.clone().unwrap_or_else(default_firmware),
            icount: self.icount,
            pace: if self.fast {
                Pace::Fast
            } else {
                Pace::Realtime
            },
            looping: self.looping,
            faults,
            link: self.link.clone(),
        })
    }
}

/// Runs the bench until the audio ends (or forever with --loop) or Ctrl-C.
pub fn run(args: &McuArgs, out: &mut impl Write) -> anyhow::Result<()> {
    let options = args.options()?;
    let bench = Harness::start(options).map_err(|e| match e {
        HarnessError::Qemu(q @ QemuError::Missing) => BadInput::from_error(q),
        other => anyhow::Error::new(other),
    })?;
    writeln!(out, "avp-hil: edge on {}", bench.path().display())?;
    out.flush()?;
    let interrupted = Arc::new(AtomicBool::new(false));
    let flag = interrupted.clone();
    ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed)).context("installing Ctrl-C")?;
    while !bench.is_done() && !interrupted.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(50));
    }
    let report = bench.stop()?;
    print_report(&report, args.json, out)
}

fn print_report(report: &HarnessReport, json: bool, out: &mut impl Write) -> anyhow::Result<()> {
    let f = &report.faults;
    if json {
        let value = serde_json::json!({
            "frames": f.frames_in,
            "frames_lost_to_faults": f.frames_lost.len(),
            "bits_flipped": f.bits_flipped,
            "bytes_dropped": f.bytes_dropped,
            "garbage_bytes": f.garbage_bytes,
            "frames_truncated": f.frames_truncated,
            "stalls": f.stalls,
            "unplugs": f.unplugs,
            "bytes_to_host": report.bytes_to_host,
            "bytes_from_host": report.bytes_from_host,
        });
        writeln!(out, "{value}")?;
    } else {
        writeln!(
            out,
            "avp-hil: {} frames, {} lost to faults ({} bits flipped, {} bytes dropped, {} garbage bytes, {} truncated, {} stalls, {} unplugs)",
            f.frames_in, f.frames_lost.len(), f.bits_flipped, f.bytes_dropped, f.garbage_bytes,
            f.frames_truncated, f.stalls, f.unplugs
        )?;
    }
    Ok(())
}
