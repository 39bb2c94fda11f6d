//! `cargo xtask bench-mcu`: what the edge firmware costs on the emulated Cortex-M4F.
//!
//! Runs the real QEMU firmware with `-icount shift=0` (one instruction = one virtual ns) over
//! the bundled WAV as fast as it goes, with the firmware's per-stage profiler on, and the UART
//! captured to a file; reports instructions per hop by stage, flash and RAM from the ELF's
//! sections, and the wire rate against raw PCM and a 115 200 baud link.

use crate::{board_elf, image, Result};
use std::path::Path;
use std::process::Command;

/// The per-hop budget the issue sets: under 10 % of a 64 MHz core.
const BUDGET_INSTRUCTIONS: u64 = 60_000;
const PCM_BYTES_PER_S: f64 = 32_000.0;
/// 8N1: ten bits on the line per byte.
const UART_115200_BYTES_PER_S: f64 = 11_520.0;

pub fn run(root: &Path) -> Result {
    crate::firmware(root)?;
    let elf = board_elf(root, "edge/boards/qemu-mps2", "avp-qemu-mps2");
    let work = std::env::temp_dir().join(format!("avp-bench-mcu-{}", std::process::id()));
    std::fs::create_dir_all(&work).map_err(|e| e.to_string())?;
    let pcm = wav_pcm(&root.join("assets/demo_impacts.wav"))?;
    let pcm_path = work.join("pcm.raw");
    std::fs::write(&pcm_path, &pcm).map_err(|e| e.to_string())?;
    std::fs::write(work.join("pcm.raw.end"), b"").map_err(|e| e.to_string())?;
    let uart = work.join("uart.bin");
    let semihosting = format!(
        "enable=on,target=native,arg=avp,arg=pcm={},arg=icount,arg=profile",
        pcm_path.display()
    );
    let out = Command::new("qemu-system-arm")
        .args([
            "-machine",
            "mps2-an386",
            "-cpu",
            "cortex-m4",
            "-display",
            "none",
            "-monitor",
            "none",
        ])
        .args(["-icount", "shift=0,align=off,sleep=off"])
        .arg("-serial")
        .arg(format!("file:{}", uart.display()))
        .args(["-semihosting-config", &semihosting])
        .arg("-kernel")
        .arg(&elf)
        .output()
        .map_err(|e| format!("cannot run qemu-system-arm ({e}); run `cargo xtask setup`"))?;
    let console = String::from_utf8_lossy(&out.stdout);
    let profile = console
        .lines()
        .find_map(|l| l.split("avp-profile ").nth(1))
        .ok_or("the firmware printed no profile line")?;
    let wire = std::fs::metadata(&uart).map_err(|e| e.to_string())?.len();
    let _ = std::fs::remove_dir_all(&work);
    report(profile, &elf, wire, pcm.len())
}

fn report(profile: &str, elf: &Path, wire_bytes: u64, pcm_bytes: usize) -> Result {
    let fields: Vec<(&str, &str)> = profile
        .split_whitespace()
        .filter_map(|kv| kv.split_once('='))
        .collect();
    let total: u64 = fields
        .iter()
        .find(|(k, _)| *k == "total")
        .and_then(|(_, v)| v.parse().ok())
        .unwrap_or(0);
    println!("edge firmware on QEMU mps2-an386 (Cortex-M4F), bundled demo WAV:");
    println!(
        "  per hop ({}):",
        profile
            .split_whitespace()
            .take(2)
            .collect::<Vec<_>>()
            .join(", ")
    );
    for (k, v) in fields.iter().skip(2) {
        println!("    {k:<9} {v:>7}");
    }
    let verdict = if total <= BUDGET_INSTRUCTIONS {
        "within"
    } else {
        "OVER"
    };
    println!("  {verdict} the {BUDGET_INSTRUCTIONS}-instruction budget per 10 ms hop ({:.1} % of a 64 MHz core if 1 instruction/cycle)", total as f64 / 640_000.0 * 100.0);
    let bytes = std::fs::read(elf).map_err(|e| format!("cannot read {}: {e}", elf.display()))?;
    // Flash is what the image path loads (as `cargo xtask flash` does for the XIAO).
    let flash: usize = image::load_sections(&bytes)?
        .iter()
        .map(|s| s.data.len())
        .sum();
    let ram: u64 = image::section_sizes(&bytes)?
        .iter()
        .filter(|(n, _)| [".data", ".bss", ".uninit"].contains(&n.as_str()))
        .map(|(_, s)| s)
        .sum();
    println!(
        "  flash {flash} B ({:.1} KiB), static RAM {ram} B ({:.1} KiB) plus stack",
        flash as f64 / 1024.0,
        ram as f64 / 1024.0
    );
    let seconds = pcm_bytes as f64 / PCM_BYTES_PER_S;
    let rate = wire_bytes as f64 / seconds;
    println!(
        "  wire: {rate:.0} B/s against {PCM_BYTES_PER_S:.0} B/s of raw 16-bit PCM ({:.2}x smaller), {:.1} % of a 115 200 baud link",
        PCM_BYTES_PER_S / rate,
        rate / UART_115200_BYTES_PER_S * 100.0
    );
    Ok(())
}

/// The sample bytes of a PCM WAV (the `data` chunk).
fn wav_pcm(path: &Path) -> Result<Vec<u8>> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let mut at = 12;
    while let Some(header) = bytes.get(at..at + 8) {
        let len = u32::from_le_bytes([header[4], header[5], header[6], header[7]]) as usize;
        if &header[..4] == b"data" {
            return bytes
                .get(at + 8..at + 8 + len)
                .map(<[u8]>::to_vec)
                .ok_or_else(|| "truncated WAV".into());
        }
        at += 8 + len + (len & 1);
    }
    Err(format!("{} has no data chunk", path.display()))
}
