//! Fault injection on the edge→host byte stream, with exact accounting of what it broke.
//!
//! The injector sits where a cable would be. It sees the MCU's output frame by frame (split
//! at the `0x00` delimiters), damages frames or whole stretches of time as the [`FaultSpec`]
//! says, and records every feature frame it damaged or swallowed by sequence number, so a
//! test can check the host's loss counters against what was really injected.
//!
//! Spec syntax (`--faults`), comma-separated, any combination:
//! `ber=1e-4` bit error rate; `drop=1e-3` byte drop probability; `garbage=2s:64` a burst of
//! 64 random bytes every 2 s; `truncate=0.01` probability that a frame loses its tail;
//! `stall=5s:200ms` the link stops for 200 ms every 5 s; `unplug=10s:300ms` the device node
//! disappears for 300 ms every 10 s; `rename=true` each replug comes back under the next name
//! (`ttyACM0` → `ttyACM1`, as a re-enumerated USB device does); `reboot=20s` the MCU reboots
//! every 20 s (clock and numbering restart; in-process MCU only); `drift=50` edge clock error
//! in ppm; `seed=7`.

use avp_protocol::edge_link::{EdgeMsg, EdgeMsgDecoder};
use avp_protocol::rng::SplitMix64;
use std::collections::BTreeSet;
use std::time::Duration;

/// A periodic fault: every `period`, lasting `length` (a byte count for garbage).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Periodic {
    /// Time between starts.
    pub period: Duration,
    /// Duration (stall, unplug).
    pub length: Duration,
}

/// What to inject.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FaultSpec {
    /// Probability per bit of a flip.
    pub bit_error_rate: f64,
    /// Probability per byte of being dropped.
    pub byte_drop: f64,
    /// Garbage bursts: period and number of bytes.
    pub garbage: Option<(Duration, usize)>,
    /// Probability per frame of losing its tail.
    pub truncate: f64,
    /// Link stalls.
    pub stall: Option<Periodic>,
    /// Unplug/replug cycles.
    pub unplug: Option<Periodic>,
    /// Each replug comes back under the next device name.
    pub rename: bool,
    /// MCU reboots: their period.
    pub reboot: Option<Duration>,
    /// Edge clock error, ppm.
    pub drift_ppm: i32,
    /// Random seed.
    pub seed: u64,
}

/// Why a fault spec was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("bad --faults entry {entry:?}: {reason}")]
pub struct FaultSpecError {
    entry: String,
    reason: String,
}

impl std::str::FromStr for FaultSpec {
    type Err = FaultSpecError;

    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        let mut out = FaultSpec::default();
        for entry in spec.split(',').map(str::trim).filter(|e| !e.is_empty()) {
            out.apply(entry).map_err(|reason| FaultSpecError {
                entry: entry.into(),
                reason,
            })?;
        }
        Ok(out)
    }
}

impl FaultSpec {
    /// True when nothing is injected.
    pub fn is_clean(&self) -> bool {
        *self
            == FaultSpec {
                seed: self.seed,
                ..FaultSpec::default()
            }
    }

    fn apply(&mut self, entry: &str) -> Result<(), String> {
        let (key, value) = entry.split_once('=').ok_or("expected key=value")?;
        match key {
            "ber" => self.bit_error_rate = probability(value)?,
            "drop" => self.byte_drop = probability(value)?,
            "truncate" => self.truncate = probability(value)?,
            "garbage" => {
                let (period, bytes) = value.split_once(':').ok_or("expected PERIOD:BYTES")?;
                let bytes = bytes.parse().map_err(|_| "bytes must be a whole number")?;
                self.garbage = Some((duration(period)?, bytes));
            }
            "stall" => self.stall = Some(periodic(value)?),
            "unplug" => self.unplug = Some(periodic(value)?),
            "rename" => self.rename = value.parse().map_err(|_| "rename is true or false")?,
            "reboot" => self.reboot = Some(duration(value)?),
            "drift" => self.drift_ppm = value.parse().map_err(|_| "drift is whole ppm")?,
            "seed" => self.seed = value.parse().map_err(|_| "seed is a whole number")?,
            _ => {
                return Err(
                    "unknown fault (ber, drop, garbage, truncate, stall, unplug, rename, reboot, drift, seed)"
                        .into(),
                )
            }
        }
        Ok(())
    }
}

fn probability(v: &str) -> Result<f64, String> {
    match v.parse::<f64>() {
        Ok(p) if (0.0..=1.0).contains(&p) => Ok(p),
        _ => Err("expected a probability in [0, 1]".into()),
    }
}

/// `250ms`, `2s`, `1.5s`.
pub fn duration(v: &str) -> Result<Duration, String> {
    let (number, scale) = if let Some(ms) = v.strip_suffix("ms") {
        (ms, 1e-3)
    } else if let Some(s) = v.strip_suffix('s') {
        (s, 1.0)
    } else {
        return Err(format!("{v:?} needs a unit (ms or s)"));
    };
    match number.parse::<f64>() {
        Ok(x) if x.is_finite() && x > 0.0 => Ok(Duration::from_secs_f64(x * scale)),
        _ => Err(format!("{v:?} is not a positive duration")),
    }
}

fn periodic(v: &str) -> Result<Periodic, String> {
    let (period, length) = v.split_once(':').ok_or("expected PERIOD:LENGTH")?;
    let p = Periodic {
        period: duration(period)?,
        length: duration(length)?,
    };
    if p.length >= p.period {
        return Err("the fault must be shorter than its period".into());
    }
    Ok(p)
}

/// What the injector did, for comparison with the host's counters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FaultReport {
    /// Feature frames the MCU produced (seen on the wire, intact, before injection).
    pub frames_in: u64,
    /// Feature frames damaged or swallowed, by sequence number.
    pub frames_lost: BTreeSet<u32>,
    /// Bits flipped.
    pub bits_flipped: u64,
    /// Bytes dropped.
    pub bytes_dropped: u64,
    /// Garbage bytes inserted.
    pub garbage_bytes: u64,
    /// Frames truncated.
    pub frames_truncated: u64,
    /// Stalls and unplugs performed.
    pub stalls: u64,
    /// Unplug/replug cycles performed.
    pub unplugs: u64,
    /// Host time ([`avp_protocol::host_time`], µs) at which each replug completed.
    pub replug_times_us: Vec<u64>,
    /// The device name each renamed replug came back under.
    pub renames: Vec<std::path::PathBuf>,
    /// MCU reboots performed.
    pub reboots: u64,
    /// Host time ([`avp_protocol::host_time`], µs) of each reboot.
    pub reboot_times_us: Vec<u64>,
}

/// The injector's generator: the workspace's SplitMix64, its counter started at
/// `seed ^ GAMMA`, so a seed gives the same fault pattern as before it was shared.
fn fault_rng(seed: u64) -> SplitMix64 {
    SplitMix64::new(seed ^ SplitMix64::GAMMA)
}

/// A piece of the stream to the host: one frame as sent (maybe damaged), or garbage.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    /// The bytes.
    pub bytes: Vec<u8>,
    /// The feature frame's sequence number if it goes out intact.
    pub intact_seq: Option<u32>,
}

/// Link state at a moment, from the periodic faults.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkPhase {
    /// Bytes flow.
    Up,
    /// Bytes wait: the bench stops reading from the MCU.
    Stalled,
    /// The device node is gone: the MCU's output is lost.
    Unplugged,
}

/// The injector: frame-aware byte damage plus the periodic link phases.
pub struct FaultInjector {
    spec: FaultSpec,
    rng: SplitMix64,
    report: FaultReport,
    frame: Vec<u8>,
    /// The next frame follows garbage with no delimiter after it: it will not decode.
    next_frame_spoiled: bool,
    next_garbage_us: u64,
    /// Reads the MCU's original frames, to learn their sequence numbers.
    decoder: EdgeMsgDecoder,
}

impl FaultInjector {
    /// An injector for `spec`.
    pub fn new(spec: FaultSpec) -> Self {
        let next_garbage_us = spec.garbage.map_or(u64::MAX, |(p, _)| p.as_micros() as u64);
        Self {
            rng: fault_rng(spec.seed),
            spec,
            report: FaultReport::default(),
            frame: Vec::new(),
            next_frame_spoiled: false,
            next_garbage_us,
            decoder: EdgeMsgDecoder::new(),
        }
    }

    /// The spec being injected.
    pub fn spec(&self) -> &FaultSpec {
        &self.spec
    }

    /// What has been injected so far.
    pub fn report(&self) -> &FaultReport {
        &self.report
    }

    /// Mutable report (the bench records stalls and replugs it performs).
    pub fn report_mut(&mut self) -> &mut FaultReport {
        &mut self.report
    }

    /// The link phase at `t_us` (µs since the bench started).
    pub fn phase(&self, t_us: u64) -> LinkPhase {
        let within = |p: Option<Periodic>| {
            p.is_some_and(|p| {
                let period = p.period.as_micros() as u64;
                // Faults start one period in, so the host always gets a clean start.
                t_us >= period && t_us % period < p.length.as_micros() as u64
            })
        };
        if within(self.spec.unplug) {
            LinkPhase::Unplugged
        } else if within(self.spec.stall) {
            LinkPhase::Stalled
        } else {
            LinkPhase::Up
        }
    }

    /// MCU output while the device is unplugged: lost, frames counted.
    pub fn swallow(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.frame.push(b);
            if b == 0 {
                let frame = std::mem::take(&mut self.frame);
                let _ = self.note_frame(&frame, true);
            }
        }
    }

    /// MCU output while the link is up: appends what goes on to the host, frame by frame.
    pub fn pass(&mut self, bytes: &[u8], t_us: u64, out: &mut impl Extend<Chunk>) {
        for &b in bytes {
            self.frame.push(b);
            if b == 0 {
                let frame = std::mem::take(&mut self.frame);
                out.extend(Some(self.emit_frame(frame)));
                out.extend(self.maybe_garbage(t_us));
            }
        }
    }

    /// A frame that was on its way to the host when the cable was pulled: lost after all.
    pub fn lost_in_flight(&mut self, chunk: &Chunk) {
        if let Some(seq) = chunk.intact_seq {
            self.report.frames_lost.insert(seq);
        }
    }

    fn maybe_garbage(&mut self, t_us: u64) -> Option<Chunk> {
        let (period, bytes) = self.spec.garbage?;
        if t_us < self.next_garbage_us || bytes == 0 {
            return None;
        }
        self.next_garbage_us = t_us + period.as_micros() as u64;
        let garbage: Vec<u8> = (0..bytes).map(|_| self.rng.next_u64() as u8).collect();
        self.report.garbage_bytes += bytes as u64;
        // Garbage not ending in a delimiter runs into the next frame and spoils it.
        self.next_frame_spoiled |= garbage.last() != Some(&0);
        Some(Chunk {
            bytes: garbage,
            intact_seq: None,
        })
    }

    fn emit_frame(&mut self, mut frame: Vec<u8>) -> Chunk {
        let original = frame.clone();
        let mut damaged = std::mem::take(&mut self.next_frame_spoiled);
        if frame.len() > 1 && self.rng.chance(self.spec.truncate) {
            let keep = (self.rng.next_u64() as usize) % (frame.len() - 1);
            // The tail goes, the delimiter stays: the host sees a short frame.
            frame.drain(keep..frame.len() - 1);
            self.report.frames_truncated += 1;
            damaged = true;
        }
        let delimiter_lost = self.damage_bytes(&mut frame, &mut damaged);
        let seq = self.note_frame(&original, damaged);
        // A flipped or dropped delimiter merges this frame with the next.
        self.next_frame_spoiled |= delimiter_lost;
        Chunk {
            bytes: frame,
            intact_seq: seq.filter(|_| !damaged),
        }
    }

    /// Bit flips and byte drops; returns true if the closing delimiter did not survive.
    fn damage_bytes(&mut self, frame: &mut Vec<u8>, damaged: &mut bool) -> bool {
        let ber = self.spec.bit_error_rate;
        let drop = self.spec.byte_drop;
        if ber == 0.0 && drop == 0.0 {
            return false;
        }
        let mut kept = Vec::with_capacity(frame.len());
        for &b in frame.iter() {
            if self.rng.chance(drop) {
                self.report.bytes_dropped += 1;
                *damaged = true;
                continue;
            }
            let mut byte = b;
            for bit in 0..8 {
                if self.rng.chance(ber) {
                    byte ^= 1 << bit;
                    self.report.bits_flipped += 1;
                    *damaged = true;
                }
            }
            kept.push(byte);
        }
        // A zero created inside the frame splits it (both parts are bad: `damaged` is set);
        // only a lost final zero merges the frame with the next one.
        let delimiter_lost = kept.last() != Some(&0);
        *frame = kept;
        delimiter_lost
    }

    /// Counts a feature frame and records it lost if so; returns its sequence number.
    fn note_frame(&mut self, original: &[u8], lost: bool) -> Option<u32> {
        let mut seq = None;
        self.decoder.feed(original, |m| {
            if let Ok(EdgeMsg::Frame(f)) = m {
                seq = Some(f.seq);
            }
        });
        if let Some(seq) = seq {
            self.report.frames_in += 1;
            if lost {
                self.report.frames_lost.insert(seq);
            }
        }
        seq
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The injector's copy of SplitMix64 counted from `seed ^ GAMMA`, one step ahead of the
    /// reference stream: seed 0 gives the reference's second output first.
    #[test]
    fn fault_stream_is_the_shared_generator_seeded_as_before() {
        let mut r = fault_rng(0);
        assert_eq!(r.next_u64(), 0x6E78_9E6A_A1B9_65F4);
        assert_eq!(r.next_u64(), 0x06C4_5D18_8009_454F);
    }

    #[test]
    fn rename_and_reboot_parse_and_bad_values_are_refused() {
        let spec: FaultSpec = "unplug=3s:300ms,rename=true,reboot=20s".parse().unwrap();
        assert!(spec.rename);
        assert_eq!(spec.reboot, Some(Duration::from_secs(20)));
        assert!(!spec.is_clean());
        let err = "rename=maybe".parse::<FaultSpec>().unwrap_err();
        assert!(err.to_string().contains("true or false"), "{err}");
        assert!("reboot=0s".parse::<FaultSpec>().is_err());
    }
}
