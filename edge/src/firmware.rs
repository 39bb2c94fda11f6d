//! The firmware core: the one state machine every board runs, sans I/O.
//!
//! A board layer (QEMU, the XIAO nRF52840, or the in-process emulation on the host) owns the
//! microphone, the serial port and a clock. It hands audio hops and received bytes to
//! [`Firmware`], and transmits what [`Firmware::pop_tx`] gives it. Nothing here blocks, so a
//! slow link can never stall audio capture: when the output queue is full, feature frames
//! are dropped and counted (their sequence numbers are still used, so the host sees the gap).

use avp_protocol::edge_link::{
    Config, CostUnit, DspConfig, EdgeMsg, FeatureFrame, Heartbeat, Hello, HostMsg, HostMsgDecoder,
    Pong, EDGE_MSG_MAX_WIRE,
};
use avp_protocol::PROTOCOL_VERSION;
use heapless::{Deque, Vec};

use crate::frontend::{Features, FrontEnd};
use crate::profile::{Stage, StageTimer};
use crate::{quant, FRAME_LEN, HOP_LEN, HOP_US, N_MELS, SAMPLE_RATE_HZ};

/// One encoded frame, ready for the UART.
pub type WireFrame = Vec<u8, EDGE_MSG_MAX_WIRE>;

/// Depth of the output queue: 32 frames are 320 ms of features, enough to ride out a host
/// that stops reading for a moment without dropping anything.
pub const TX_QUEUE_LEN: usize = 32;

/// Hops whose first-sample time the core remembers: a frame completes 3 hops after it starts.
const HOP_TIMES: usize = FRAME_LEN.div_ceil(HOP_LEN);

/// Who is running the core.
#[derive(Debug, Clone, Copy)]
pub struct BoardInfo {
    /// Board name for the hello, e.g. `"mps2-an386"`.
    pub board: &'static str,
    /// What the board's cost counter counts.
    pub cost_unit: CostUnit,
}

/// The front end's description as the host needs it to read frames.
pub fn dsp_config() -> DspConfig {
    DspConfig {
        sample_rate_hz: SAMPLE_RATE_HZ,
        frame_len: FRAME_LEN as u16,
        hop_len: HOP_LEN as u16,
        n_mels: N_MELS as u8,
        fmin_hz: 0.0,
        fmax_hz: (SAMPLE_RATE_HZ / 2) as f32,
        mel_floor_db: quant::FLOOR_DB,
        mel_step_db: quant::STEP_DB,
        onset_strength_scale: quant::ONSET_STRENGTH_SCALE,
        onset_offset_us: crate::onset::ONSET_TIME_CORRECTION_US,
    }
}

/// Counters reported in heartbeats.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Feature frames handed to the board for transmission.
    pub frames_sent: u32,
    /// Feature frames dropped because the output queue was full.
    pub frames_dropped: u32,
    /// Audio blocks the board lost before the core saw them.
    pub audio_blocks_dropped: u32,
    /// Corrupt frames received from the host.
    pub host_rx_errors: u32,
}

/// Running cost per hop (cycles or instructions, as the board measures).
#[derive(Debug, Clone, Copy, Default)]
struct CostStats {
    sum: u64,
    hops: u32,
    max: u32,
}

impl CostStats {
    fn add(&mut self, cost: u32) {
        self.sum = self.sum.saturating_add(u64::from(cost));
        self.hops = self.hops.saturating_add(1);
        self.max = self.max.max(cost);
    }

    fn mean(&self) -> u32 {
        match self.hops {
            0 => 0,
            n => (self.sum / u64::from(n)).min(u64::from(u32::MAX)) as u32,
        }
    }
}

/// The firmware core. About 4 KB of state, all of it inline: place it in a `static`.
pub struct Firmware {
    info: BoardInfo,
    front_end: FrontEnd,
    rx: HostMsgDecoder,
    /// Edge time of the first byte of the frame being received.
    rx_frame_start_us: u64,
    tx: Deque<WireFrame, TX_QUEUE_LEN>,
    config: Config,
    streaming: bool,
    next_seq: u32,
    hop_times: [u64; HOP_TIMES],
    hops_seen: u32,
    next_heartbeat_us: u64,
    counters: Counters,
    cost: CostStats,
}

impl Firmware {
    /// Default configuration: heartbeat every second, the detector's own onset settings.
    pub fn default_config() -> Config {
        Config {
            heartbeat_interval_ms: 1000,
            onset_threshold: quant::onset_strength_to_u16(crate::onset::THRESHOLD_MARGIN_DB),
            onset_refractory_ms: (crate::onset::REFRACTORY_FRAMES as u64 * HOP_US / 1000) as u16,
        }
    }

    /// A core that streams from the start, so a host that opens the port late still hears it.
    pub fn new(info: BoardInfo) -> Self {
        Self {
            info,
            front_end: FrontEnd::new(),
            rx: HostMsgDecoder::new(),
            rx_frame_start_us: 0,
            tx: Deque::new(),
            config: Self::default_config(),
            streaming: true,
            next_seq: 0,
            hop_times: [0; HOP_TIMES],
            hops_seen: 0,
            next_heartbeat_us: 0,
            counters: Counters::default(),
            cost: CostStats::default(),
        }
    }

    /// Call once at boot: queues the hello.
    pub fn boot(&mut self, now_us: u64) {
        self.next_heartbeat_us = now_us.saturating_add(self.heartbeat_period_us());
        self.queue_control(&EdgeMsg::Hello(self.hello()));
    }

    /// One 10 ms block of microphone samples; `t_first_sample_us` is the edge time of its
    /// first sample. Returns the features if a frame completed (the board may ignore them).
    pub fn audio_hop(&mut self, hop: &[i16; HOP_LEN], t_first_sample_us: u64) -> Option<Features> {
        self.audio_hop_timed(hop, t_first_sample_us, &mut ())
    }

    /// [`Firmware::audio_hop`], reporting the end of each stage to `timer`.
    pub fn audio_hop_timed(
        &mut self,
        hop: &[i16; HOP_LEN],
        t_first_sample_us: u64,
        timer: &mut impl StageTimer,
    ) -> Option<Features> {
        let this_hop = self.hops_seen as usize;
        if let Some(slot) = self.hop_times.get_mut(this_hop % HOP_TIMES) {
            *slot = t_first_sample_us;
        }
        self.hops_seen = self.hops_seen.wrapping_add(1);
        let features = self.front_end.push_hop_timed(hop, timer)?;
        // The frame started HOP_TIMES - 1 hops before the hop that completed it, which is the
        // slot this hop's successor will overwrite: (this_hop + 1) mod HOP_TIMES.
        let start = (this_hop + 1) % HOP_TIMES;
        if self.streaming {
            // Numbers are spent only on frames meant for the host, so a gap is always loss.
            let frame = FeatureFrame {
                seq: self.next_seq,
                t_edge_us: self
                    .hop_times
                    .get(start)
                    .copied()
                    .unwrap_or(t_first_sample_us),
                mel: features.mel_q,
                onset_strength: features.onset_strength_q,
                onset: features.onset,
            };
            self.next_seq = self.next_seq.wrapping_add(1);
            self.queue_frame(&EdgeMsg::Frame(frame));
        }
        timer.end(Stage::Encode);
        Some(features)
    }

    /// The board lost `blocks` audio blocks (e.g. a DMA overrun) before handing them over.
    pub fn audio_dropped(&mut self, blocks: u32) {
        self.counters.audio_blocks_dropped =
            self.counters.audio_blocks_dropped.saturating_add(blocks);
    }

    /// What processing the last hop cost, in the board's [`BoardInfo::cost_unit`].
    pub fn hop_cost(&mut self, cost: u32) {
        self.cost.add(cost);
    }

    /// Bytes received from the host; `now_us` stamps pongs. Boards that can should pass
    /// bytes as they arrive: a ping is stamped with the arrival of its first byte, so a slow
    /// UART (QEMU's delivers byte by byte) does not bias the clock mapping.
    pub fn receive(&mut self, bytes: &[u8], now_us: u64) {
        for &byte in bytes {
            if self.rx.pending() == 0 && byte != 0 {
                self.rx_frame_start_us = now_us;
            }
            match self.rx.push(byte) {
                Some(Ok(msg)) => self.handle(msg, self.rx_frame_start_us, now_us),
                Some(Err(_)) => {
                    self.counters.host_rx_errors = self.counters.host_rx_errors.saturating_add(1)
                }
                None => {}
            }
        }
    }

    /// Call often (at least every hop): sends the heartbeat when due.
    pub fn tick(&mut self, now_us: u64) {
        let period = self.heartbeat_period_us();
        if period == 0 || now_us < self.next_heartbeat_us {
            return;
        }
        self.next_heartbeat_us = now_us.saturating_add(period);
        self.queue_control(&EdgeMsg::Heartbeat(self.heartbeat(now_us)));
    }

    /// The next frame to transmit, oldest first.
    pub fn pop_tx(&mut self) -> Option<WireFrame> {
        self.tx.pop_front()
    }

    /// Counters as reported in heartbeats.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// `rx_us`: arrival of the message's first byte; `now_us`: its last (the pong leaves
    /// next: it jumps the queue).
    fn handle(&mut self, msg: HostMsg, rx_us: u64, now_us: u64) {
        match msg {
            HostMsg::Ping(ping) => self.queue_control(&EdgeMsg::Pong(Pong {
                id: ping.id,
                t_host_us: ping.t_host_us,
                t_edge_rx_us: rx_us,
                t_edge_tx_us: now_us,
            })),
            HostMsg::Configure(config) => {
                self.apply(config);
                self.queue_control(&EdgeMsg::ConfigAck(self.config.clone()));
            }
            HostMsg::StartStreaming => self.streaming = true,
            HostMsg::StopStreaming => self.streaming = false,
            HostMsg::RequestHello => self.queue_control(&EdgeMsg::Hello(self.hello())),
        }
    }

    /// Applies what the detector accepts and reports back what is in effect.
    fn apply(&mut self, config: Config) {
        let onset = self.front_end.onset_mut();
        onset.set_threshold(quant::onset_strength_from_u16(config.onset_threshold));
        onset.set_refractory_ms(config.onset_refractory_ms);
        self.config = Config {
            heartbeat_interval_ms: config.heartbeat_interval_ms,
            onset_threshold: quant::onset_strength_to_u16(onset.threshold()),
            onset_refractory_ms: onset.refractory_ms(),
        };
    }

    fn hello(&self) -> Hello {
        let mut firmware_version = heapless::String::new();
        let _ = firmware_version.push_str(env!("CARGO_PKG_VERSION"));
        let mut board = heapless::String::new();
        for c in self.info.board.chars() {
            if board.push(c).is_err() {
                break;
            }
        }
        Hello {
            protocol_version: PROTOCOL_VERSION,
            firmware_version,
            board,
            dsp: dsp_config(),
        }
    }

    fn heartbeat(&self, now_us: u64) -> Heartbeat {
        Heartbeat {
            t_edge_us: now_us,
            frames_sent: self.counters.frames_sent,
            frames_dropped: self.counters.frames_dropped,
            audio_blocks_dropped: self.counters.audio_blocks_dropped,
            host_rx_errors: self.counters.host_rx_errors,
            cost_per_hop_mean: self.cost.mean(),
            cost_per_hop_max: self.cost.max,
            cost_unit: self.info.cost_unit,
        }
    }

    fn heartbeat_period_us(&self) -> u64 {
        u64::from(self.config.heartbeat_interval_ms) * 1000
    }

    /// Feature frames wait their turn; a full queue drops the new frame.
    fn queue_frame(&mut self, msg: &EdgeMsg) {
        let queued = encode(msg).is_some_and(|frame| self.tx.push_back(frame).is_ok());
        if queued {
            self.counters.frames_sent = self.counters.frames_sent.saturating_add(1);
        } else {
            self.counters.frames_dropped = self.counters.frames_dropped.saturating_add(1);
        }
    }

    /// Control replies jump the queue (a pong must leave promptly for clock mapping); if the
    /// queue is full they take the place of the newest feature frame.
    fn queue_control(&mut self, msg: &EdgeMsg) {
        let Some(frame) = encode(msg) else { return };
        if self.tx.is_full() && self.tx.pop_back().is_some() {
            self.counters.frames_sent = self.counters.frames_sent.saturating_sub(1);
            self.counters.frames_dropped = self.counters.frames_dropped.saturating_add(1);
        }
        let _ = self.tx.push_front(frame);
    }
}

fn encode(msg: &EdgeMsg) -> Option<WireFrame> {
    let mut buf = [0u8; EDGE_MSG_MAX_WIRE];
    let len = avp_protocol::encode(msg, &mut buf).ok()?;
    Vec::from_slice(buf.get(..len)?).ok()
}

/// Runs a fresh core over a whole recording on its own sample clock (edge time 0 at the
/// first sample, heartbeats included), handing each transmitted frame to `sink`: the exact
/// bytes an MCU would send for this audio. A trailing partial hop is not sent, as on the MCU.
pub fn stream_recording(info: BoardInfo, pcm: &[i16], mut sink: impl FnMut(&[u8])) {
    let mut core = Firmware::new(info);
    core.boot(0);
    let mut t_us = 0;
    for hop in pcm.chunks_exact(HOP_LEN) {
        if let Ok(hop) = <&[i16; HOP_LEN]>::try_from(hop) {
            core.audio_hop(hop, t_us);
        }
        t_us += crate::HOP_US;
        core.tick(t_us);
        while let Some(frame) = core.pop_tx() {
            sink(&frame);
        }
    }
}
