//! `avp listen`: the live edge stream with statistics, from a serial device or from a local
//! microphone run through the same firmware core in process.

use crate::edge_link::{
    ClockEstimate, Discovery, EdgeEvent, EdgeLink, EdgeSession, LinkError, LinkOptions,
    SessionCounters,
};
use crate::microphone::{Microphone, MicrophoneError};
use crate::BadInput;
use avp_edge::firmware::{BoardInfo, Firmware};
use avp_protocol::edge_link::CostUnit;
use avp_protocol::host_time;
use serde::Serialize;
use std::io::Write;
use std::time::{Duration, Instant};

/// `avp listen --port DEV | --audio [DEVICE]`
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["port", "audio"])))]
pub struct ListenArgs {
    /// Serial device of the edge board or bench pty; `auto` finds the board by USB id.
    #[arg(long, value_name = "DEV")]
    pub port: Option<String>,
    /// Run the edge front end on a local microphone (default input device if no name).
    #[arg(long, value_name = "DEVICE", num_args = 0..=1, default_missing_value = "")]
    pub audio: Option<String>,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Print a final JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

/// The final summary (`--json`).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ListenSummary {
    /// Where the stream came from.
    pub source: String,
    /// Seconds listened.
    pub duration_s: f64,
    /// Feature frames received.
    pub frames: u64,
    /// Mean frame rate.
    pub frames_per_s: f64,
    /// Frames lost (sequence gaps).
    pub lost: u64,
    /// Duplicate or late frames.
    pub late: u64,
    /// Edge reboots seen.
    pub restarts: u64,
    /// Frames rejected for a bad CRC.
    pub crc_errors: u64,
    /// Frames rejected for bad COBS, truncation, oversize, version or content.
    pub framing_errors: u64,
    /// Bytes thrown away while resynchronising.
    pub bytes_discarded: u64,
    /// Onsets flagged.
    pub onsets: u64,
    /// Reconnections after the device went away.
    pub reconnects: u64,
    /// Edge minus host clock, ms.
    pub clock_offset_ms: Option<f64>,
    /// Edge clock rate error, ppm.
    pub clock_drift_ppm: Option<f64>,
    /// RMS residual of the clock fit, ms.
    pub clock_residual_ms: Option<f64>,
    /// Frames the edge dropped from a full output queue (from its heartbeat).
    pub edge_frames_dropped: Option<u32>,
    /// Frames whose edge time mapped after their arrival (stamped at arrival instead).
    pub future_frames: u64,
    /// Frames a clock refit would have stamped before the frame ahead of them (held at its time).
    pub frames_held_back: u64,
    /// Pongs that answered no ping in flight, or out of the round-trip bound (ignored).
    pub pongs_ignored: u64,
    /// Mid-run changes of the edge's DSP description.
    pub dsp_changes: u64,
}

impl ListenSummary {
    fn new(source: String, elapsed: Duration, counters: &SessionCounters, frames: u64) -> Self {
        let d = &counters.decode;
        let seconds = elapsed.as_secs_f64();
        Self {
            source,
            duration_s: seconds,
            frames,
            frames_per_s: if seconds > 0.0 {
                frames as f64 / seconds
            } else {
                0.0
            },
            lost: counters.seq.lost,
            late: counters.seq.late,
            restarts: counters.seq.restarts,
            crc_errors: d.bad_crc,
            framing_errors: d.cobs + d.truncated + d.oversize + d.unknown_version + d.malformed,
            bytes_discarded: d.bytes_discarded,
            onsets: counters.onsets,
            reconnects: 0,
            clock_offset_ms: None,
            clock_drift_ppm: None,
            clock_residual_ms: None,
            edge_frames_dropped: None,
            future_frames: 0,
            frames_held_back: 0,
            pongs_ignored: 0,
            dsp_changes: counters.dsp_changes,
        }
    }

    fn with_clock(mut self, clock: Option<ClockEstimate>) -> Self {
        if let Some(c) = clock {
            self.clock_offset_ms = Some(c.offset_us / 1e3);
            self.clock_drift_ppm = Some(c.drift_ppm);
            self.clock_residual_ms = Some(c.residual_us / 1e3);
        }
        self
    }

    /// The live one-line status.
    pub fn status_line(&self, rate: f64, connected: bool) -> String {
        let clock = match (
            self.clock_offset_ms,
            self.clock_drift_ppm,
            self.clock_residual_ms,
        ) {
            (Some(o), Some(d), Some(r)) => {
                format!("offset {o:.3} ms drift {d:+.1} ppm residual {r:.3} ms")
            }
            _ => "clock: waiting for pongs".into(),
        };
        format!(
            "{rate:6.1} frames/s | lost {} | crc {} | framing {} | onsets {} | {clock} | {}",
            self.lost,
            self.crc_errors,
            self.framing_errors,
            self.onsets,
            if connected { "link up" } else { "LINK DOWN" }
        )
    }
}

/// Runs `avp listen`.
pub fn run(args: &ListenArgs, out: &mut impl Write) -> anyhow::Result<()> {
    let deadline = match args.duration {
        Some(s) if !(s.is_finite() && s > 0.0) => {
            return Err(BadInput::msg(format!(
                "--duration must be a positive number of seconds, got {s}"
            )))
        }
        Some(s) => Some(Instant::now() + Duration::from_secs_f64(s)),
        None => None,
    };
    let summary = match (&args.port, &args.audio) {
        (Some(port), _) => listen_serial(port, deadline)?,
        (None, Some(device)) => listen_microphone(device, deadline)?,
        (None, None) => return Err(BadInput::msg("pass --port DEV or --audio [DEVICE]")),
    };
    eprintln!();
    if args.json {
        writeln!(out, "{}", serde_json::to_string(&summary)?)?;
    }
    Ok(())
}

fn listen_serial(port: &str, deadline: Option<Instant>) -> anyhow::Result<ListenSummary> {
    let options = if port == "auto" {
        let options = LinkOptions::auto(Discovery::Usb).map_err(BadInput::from_error)?;
        eprintln!("avp: using the edge board at {}", options.port);
        options
    } else {
        LinkOptions::new(port)
    };
    let link = EdgeLink::open(options).map_err(|e| match e {
        LinkError::Open { .. } => BadInput::from_error(e),
        other => anyhow::Error::new(other),
    })?;
    let start = Instant::now();
    let mut last = (Instant::now(), 0u64);
    loop {
        std::thread::sleep(Duration::from_millis(200));
        let state = link.state();
        if let Some(edge) = state.version_mismatch {
            anyhow::bail!(LinkError::Version {
                edge,
                host: avp_protocol::PROTOCOL_VERSION
            });
        }
        let summary = serial_summary(start.elapsed(), &state);
        if last.0.elapsed() >= Duration::from_secs(1) {
            let rate = (state.stats.frames - last.1) as f64 / last.0.elapsed().as_secs_f64();
            eprint!("\r{}", summary.status_line(rate, state.connected));
            last = (Instant::now(), state.stats.frames);
        }
        if deadline.is_some_and(|d| Instant::now() >= d) {
            return Ok(summary);
        }
    }
}

fn serial_summary(elapsed: Duration, state: &crate::edge_link::LinkState) -> ListenSummary {
    // The device in use: `--port auto` may have found the board under another name.
    let mut summary = ListenSummary::new(
        state.port.clone(),
        elapsed,
        &state.counters,
        state.stats.frames,
    )
    .with_clock(state.clock_estimate());
    summary.reconnects = state.stats.reconnects;
    summary.future_frames = state.stats.future_frames;
    summary.frames_held_back = state.stats.frames_held_back;
    summary.pongs_ignored = state.stats.pongs_unmatched + state.stats.pongs_out_of_bounds;
    summary.edge_frames_dropped = state.heartbeat.as_ref().map(|h| h.frames_dropped);
    summary
}

fn listen_microphone(device: &str, deadline: Option<Instant>) -> anyhow::Result<ListenSummary> {
    let mut mic = Microphone::open(device).map_err(|e| match e {
        MicrophoneError::NoSuchDevice { .. } => BadInput::from_error(e),
        other => anyhow::Error::new(other),
    })?;
    eprintln!(
        "avp: listening to {} at {} Hz (resampled to 16 kHz)",
        mic.name, mic.rate_hz
    );
    let mut core = Firmware::new(BoardInfo {
        board: "host-microphone",
        cost_unit: CostUnit::Cycles,
    });
    let mut session = EdgeSession::new();
    core.boot(host_time::now_us());
    let (start, mut frames) = (Instant::now(), 0u64);
    let mut last = (Instant::now(), 0u64);
    loop {
        for hop in mic.hops(Duration::from_millis(50)) {
            let t_first = host_time::now_us().saturating_sub(avp_edge::HOP_US);
            core.audio_hop(&hop, t_first);
        }
        core.tick(host_time::now_us());
        while let Some(wire) = core.pop_tx() {
            session.feed(&wire, |e| {
                frames += u64::from(matches!(e, EdgeEvent::Frame(_)))
            });
        }
        let summary = ListenSummary::new(
            mic.name.clone(),
            start.elapsed(),
            &session.counters(),
            frames,
        );
        if last.0.elapsed() >= Duration::from_secs(1) {
            let rate = (frames - last.1) as f64 / last.0.elapsed().as_secs_f64();
            eprint!("\r{}", summary.status_line(rate, true));
            last = (Instant::now(), frames);
        }
        if deadline.is_some_and(|d| Instant::now() >= d) {
            return Ok(summary);
        }
    }
}
