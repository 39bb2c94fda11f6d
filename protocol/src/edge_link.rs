//! Messages between the edge (the MCU, or its emulation) and the host, over a serial line.
//!
//! The edge streams one [`FeatureFrame`] per 10 ms hop plus periodic [`Heartbeat`]s; the host
//! pings it to map clocks and configures it. Field and variant order is the wire format (see
//! `protocol/README.md`): append nothing and reorder nothing without bumping
//! [`PROTOCOL_VERSION`].

use heapless::String;
use serde::{Deserialize, Serialize};

use crate::framing::{max_body_len, max_wire_len, Decoder};
use crate::{N_MELS, PROTOCOL_VERSION};

/// Edge → host messages. Variant indices on the wire: 0 … 4 in declaration order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum EdgeMsg {
    /// 0: who the edge is and how to read its frames; sent at boot and on
    /// [`HostMsg::RequestHello`].
    Hello(Hello),
    /// 1: one hop's features.
    Frame(FeatureFrame),
    /// 2: periodic health report.
    Heartbeat(Heartbeat),
    /// 3: answer to [`HostMsg::Ping`].
    Pong(Pong),
    /// 4: the configuration now in effect, after a [`HostMsg::Configure`] (the edge may have
    /// clamped values to what it supports).
    ConfigAck(Config),
}

/// Host → edge messages. Variant indices on the wire: 0 … 4 in declaration order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum HostMsg {
    /// 0: clock probe; the edge answers with a [`Pong`].
    Ping(Ping),
    /// 1: change the configuration; the edge answers with [`EdgeMsg::ConfigAck`].
    Configure(Config),
    /// 2: start sending [`EdgeMsg::Frame`]s.
    StartStreaming,
    /// 3: stop sending frames (heartbeats continue).
    StopStreaming,
    /// 4: ask for a [`Hello`] (the host missed the one sent at boot).
    RequestHello,
}

/// Identity and front-end description, so the host needs no hard-coded DSP constants.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    /// [`PROTOCOL_VERSION`] of the firmware.
    pub protocol_version: u8,
    /// Firmware version, e.g. `"0.1.0"`.
    pub firmware_version: String<16>,
    /// Board name, e.g. `"mps2-an386"`.
    pub board: String<24>,
    /// How the features were computed and quantised.
    pub dsp: DspConfig,
}

impl Hello {
    /// The host's check: refuse an edge that speaks another protocol version.
    pub fn check_version(&self) -> Result<(), VersionMismatch> {
        if self.protocol_version == PROTOCOL_VERSION {
            Ok(())
        } else {
            Err(VersionMismatch {
                edge: self.protocol_version,
            })
        }
    }
}

/// The edge speaks a protocol version this build does not.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error(
    "the edge speaks avp protocol v{edge}, this build speaks v{}; flash matching firmware",
    PROTOCOL_VERSION
)]
pub struct VersionMismatch {
    /// The version the edge announced (in a Hello or a frame's version byte).
    pub edge: u8,
}

/// The audio front end's parameters and the quantisation of [`FeatureFrame`]s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DspConfig {
    /// Sample rate, Hz.
    pub sample_rate_hz: u32,
    /// Analysis window length, samples.
    pub frame_len: u16,
    /// Hop between frames, samples.
    pub hop_len: u16,
    /// Mel bands in each frame (≤ [`N_MELS`]; unused bands are 0).
    pub n_mels: u8,
    /// Lowest mel filter edge, Hz.
    pub fmin_hz: f32,
    /// Highest mel filter edge, Hz.
    pub fmax_hz: f32,
    /// dB value of quantised mel 0: `value_db = floor_db + q · step_db`.
    pub mel_floor_db: f32,
    /// dB per quantisation step of a mel value.
    pub mel_step_db: f32,
    /// Onset strength quantisation: `strength = wire / scale` (must be > 0).
    pub onset_strength_scale: f32,
    /// Added to a frame's `t_edge_us` to get the time of an onset flagged on that frame
    /// (detector latency and window centring, as the edge's detector defines them).
    pub onset_offset_us: i32,
}

impl DspConfig {
    /// Dequantises a mel value to dB.
    pub fn mel_db(&self, q: u8) -> f32 {
        self.mel_floor_db + f32::from(q) * self.mel_step_db
    }

    /// Dequantises an onset strength.
    pub fn strength(&self, wire: u16) -> f32 {
        f32::from(wire) / self.onset_strength_scale
    }

    /// Quantises an onset strength (rounded, saturating): for [`Config::onset_threshold`].
    pub fn strength_to_wire(&self, strength: f32) -> u16 {
        // `as` saturates and maps NaN to 0, which is what a threshold wants.
        (strength * self.onset_strength_scale + 0.5) as u16
    }

    /// Edge time of an onset flagged on a frame starting at `t_edge_us` (saturating).
    pub fn onset_time_us(&self, t_edge_us: u64) -> u64 {
        t_edge_us.saturating_add_signed(i64::from(self.onset_offset_us))
    }
}

/// One hop of features.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureFrame {
    /// Hop counter since boot, +1 per hop produced while streaming (wrapping). Frames the
    /// edge drops itself still use a number, so the host sees every loss as a gap.
    pub seq: u32,
    /// Edge time of the hop's first sample, µs since edge boot.
    pub t_edge_us: u64,
    /// Quantised log-mel bands; see [`DspConfig::mel_db`]. 64 raw bytes on the wire.
    #[serde(with = "crate::fixed_bytes")]
    pub mel: [u8; N_MELS],
    /// Quantised onset strength; see [`DspConfig::strength`].
    pub onset_strength: u16,
    /// The edge's detector fired on this frame; see [`DspConfig::onset_time_us`].
    pub onset: bool,
}

/// Edge health, every [`Config::heartbeat_interval_ms`]. Counters are totals since boot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Heartbeat {
    /// Edge time when sent, µs since boot.
    pub t_edge_us: u64,
    /// Frames handed to the link.
    pub frames_sent: u32,
    /// Frames dropped because the output queue was full.
    pub frames_dropped: u32,
    /// Audio blocks lost before processing (DSP overrun).
    pub audio_blocks_dropped: u32,
    /// Bad frames the edge received from the host (any [`crate::FrameError`]).
    pub host_rx_errors: u32,
    /// Mean processing cost of one hop, in `cost_unit`.
    pub cost_per_hop_mean: u32,
    /// Worst processing cost of one hop, in `cost_unit`.
    pub cost_per_hop_max: u32,
    /// What the cost figures count.
    pub cost_unit: CostUnit,
}

/// Unit of [`Heartbeat`]'s cost figures. Wire indices: Cycles 0, Instructions 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum CostUnit {
    /// CPU cycles (e.g. the Cortex-M DWT cycle counter).
    Cycles,
    /// Retired instructions (e.g. QEMU's icount, which has no real cycles).
    Instructions,
}

/// Clock probe from the host.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ping {
    /// Echoed in the [`Pong`] to pair them.
    pub id: u32,
    /// Host time when sent, µs.
    pub t_host_us: u64,
}

/// The edge's answer to a [`Ping`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pong {
    /// The ping's id.
    pub id: u32,
    /// The ping's `t_host_us`, echoed.
    pub t_host_us: u64,
    /// Edge time when the ping was received, µs.
    pub t_edge_rx_us: u64,
    /// Edge time when this pong was sent, µs.
    pub t_edge_tx_us: u64,
}

impl Pong {
    /// NTP-style clock offset and round trip, given the host time this pong arrived.
    ///
    /// `offset_us` is edge clock minus host clock (`t_host ≈ t_edge − offset`), assuming
    /// symmetric delays; `rtt_us` excludes the edge's own turnaround. Wraparound-free and
    /// saturating, so nonsense inputs give nonsense numbers but never a panic.
    pub fn offset_and_rtt(&self, t_host_rx_us: u64) -> (i64, u64) {
        let (t0, t1) = (i128::from(self.t_host_us), i128::from(self.t_edge_rx_us));
        let (t2, t3) = (i128::from(self.t_edge_tx_us), i128::from(t_host_rx_us));
        let offset = ((t1 - t0) + (t2 - t3)) / 2;
        let rtt = (t3 - t0) - (t2 - t1);
        let offset = offset.clamp(i128::from(i64::MIN), i128::from(i64::MAX)) as i64;
        let rtt = rtt.clamp(0, i128::from(u64::MAX)) as u64;
        (offset, rtt)
    }
}

/// Edge settings the host may change at run time.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Config {
    /// Heartbeat period, ms; 0 turns heartbeats off.
    pub heartbeat_interval_ms: u16,
    /// Onset detection threshold in the wire units of [`FeatureFrame::onset_strength`]
    /// (integer, so the edge compares without floats; see [`DspConfig::strength_to_wire`]).
    pub onset_threshold: u16,
    /// Minimum time between two onsets, ms.
    pub onset_refractory_ms: u16,
}

/// Largest postcard encoding of an [`EdgeMsg`]: a [`FeatureFrame`] with every varint at its
/// widest (tag 1 + seq 5 + t 10 + mel 64 + strength 3 + onset 1).
pub const EDGE_MSG_MAX_SIZE: usize = 84;
/// Largest postcard encoding of a [`HostMsg`]: a [`Ping`] (tag 1 + id 5 + t 10).
pub const HOST_MSG_MAX_SIZE: usize = 16;

/// Worst-case wire frame of an [`EdgeMsg`], delimiter included.
pub const EDGE_MSG_MAX_WIRE: usize = max_wire_len(EDGE_MSG_MAX_SIZE);
/// Worst-case wire frame of a [`HostMsg`], delimiter included.
pub const HOST_MSG_MAX_WIRE: usize = max_wire_len(HOST_MSG_MAX_SIZE);

const fn max(a: usize, b: usize) -> usize {
    if a > b {
        a
    } else {
        b
    }
}

/// Largest frame body (version ‖ postcard ‖ CRC) on this link, either direction.
pub const MAX_BODY: usize = max_body_len(max(EDGE_MSG_MAX_SIZE, HOST_MSG_MAX_SIZE));
/// Largest wire frame on this link, either direction, delimiter included: size `encode`
/// buffers with this.
pub const MAX_WIRE_FRAME: usize = max(EDGE_MSG_MAX_WIRE, HOST_MSG_MAX_WIRE);

/// The host's decoder: buffer sized for the largest [`EdgeMsg`].
pub type EdgeMsgDecoder = Decoder<EdgeMsg, { EDGE_MSG_MAX_WIRE - 1 }>;
/// The edge's decoder: buffer sized for the largest [`HostMsg`].
pub type HostMsgDecoder = Decoder<HostMsg, { HOST_MSG_MAX_WIRE - 1 }>;
