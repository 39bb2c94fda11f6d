//! The firmware core in process, paced by the bench's clock: the same state machine the
//! boards run, with an edge clock that has its own offset and, if asked, drift. The
//! microphone plays a recording, or a [`LivePcm`] stream as it arrives.

use super::harness::Pace;
use super::live::LivePcm;
use super::Mcu;
use avp_edge::firmware::{BoardInfo, Firmware};
use avp_edge::{HOP_LEN, HOP_US};
use avp_protocol::edge_link::CostUnit;

/// Edge clock at bench time zero: an arbitrary, clearly non-zero offset, so a host that
/// forgets the clock mapping is caught.
const EDGE_EPOCH_US: u64 = 42_000_000;
/// Edge clock at a reboot: zero, as a real MCU's counter restarts.
const REBOOT_EPOCH_US: u64 = 0;
/// In fast mode, hops fed per bench tick at most.
const FAST_HOPS_PER_TICK: usize = 20;

/// The in-process MCU.
pub struct InProcessMcu {
    info: BoardInfo,
    core: Firmware,
    pcm: Vec<i16>,
    /// When set, the microphone hears this stream instead of `pcm`.
    live: Option<LiveMic>,
    pace: Pace,
    looping: bool,
    drift_ppm: i32,
    hops_fed: u64,
    booted: bool,
    /// The current boot: bench time it happened, edge clock then, hops fed before it.
    boot_t_us: u64,
    boot_edge_us: u64,
    boot_hop: u64,
}

/// A live microphone and its sample clock: hop j starts at `start_us + j × 10 ms` of edge
/// time, counted from the first hop heard (as a real microphone's DMA would stamp it).
struct LiveMic {
    pcm: LivePcm,
    start_us: Option<u64>,
}

impl InProcessMcu {
    /// An MCU that will hear `pcm` (16 kHz mono).
    pub fn new(pcm: Vec<i16>, pace: Pace, looping: bool, drift_ppm: i32) -> Self {
        let info = BoardInfo {
            board: "hil-inprocess",
            cost_unit: CostUnit::Cycles,
        };
        Self {
            info,
            core: Firmware::new(info),
            pcm,
            live: None,
            pace,
            looping,
            drift_ppm,
            hops_fed: 0,
            booted: false,
            boot_t_us: 0,
            boot_edge_us: EDGE_EPOCH_US,
            boot_hop: 0,
        }
    }

    /// An MCU that hears `pcm` live: each hop as soon as it has arrived; done once the stream
    /// is closed and drained.
    pub fn live(pcm: LivePcm, drift_ppm: i32) -> Self {
        let mut mcu = Self::new(Vec::new(), Pace::Realtime, false, drift_ppm);
        mcu.live = Some(LiveMic {
            pcm,
            start_us: None,
        });
        mcu
    }

    /// Feeds every hop of the live stream that has arrived by edge time `now`.
    fn feed_live(&mut self, now: u64) {
        let Some(live) = self.live.as_mut() else {
            return;
        };
        while let Some(hop) = live.pcm.take_hop() {
            // The first hop ended just now: it started one hop earlier.
            let start = *live.start_us.get_or_insert(now.saturating_sub(HOP_US));
            let since_boot = self.hops_fed - self.boot_hop;
            self.core.audio_hop(&hop, start + since_boot * HOP_US);
            self.hops_fed += 1;
        }
    }

    /// Edge clock at bench time `t_us`.
    fn edge_us(&self, t_us: u64) -> u64 {
        let t = t_us.saturating_sub(self.boot_t_us) as i128;
        self.boot_edge_us + (t + t * i128::from(self.drift_ppm) / 1_000_000) as u64
    }

    fn hops_total(&self) -> u64 {
        (self.pcm.len() / HOP_LEN) as u64
    }

    fn hop(&self, index: u64) -> Option<&[i16; HOP_LEN]> {
        let total = self.hops_total();
        if total == 0 || (!self.looping && index >= total) {
            return None;
        }
        let start = (index % total) as usize * HOP_LEN;
        self.pcm.get(start..start + HOP_LEN)?.try_into().ok()
    }

    /// Hops whose last sample the microphone has delivered by edge time `edge_us`.
    fn hops_due(&self, edge_us: u64) -> u64 {
        self.boot_hop + edge_us.saturating_sub(self.boot_edge_us) / HOP_US
    }
}

impl Mcu for InProcessMcu {
    fn advance(&mut self, t_us: u64) {
        let now = self.edge_us(t_us);
        if !self.booted {
            self.core.boot(now);
            self.booted = true;
        }
        if self.live.is_some() {
            self.feed_live(now);
            self.core.tick(now);
            return;
        }
        let due = match self.pace {
            Pace::Realtime => self.hops_due(now),
            Pace::Fast => self.hops_fed + FAST_HOPS_PER_TICK as u64,
        };
        while self.hops_fed < due {
            let Some(hop) = self.hop(self.hops_fed).copied() else {
                break;
            };
            // The sample clock is the edge clock: hop j of this boot starts at j × 10 ms.
            let t_first = self.boot_edge_us + (self.hops_fed - self.boot_hop) * HOP_US;
            self.core.audio_hop(&hop, t_first);
            self.hops_fed += 1;
        }
        self.core.tick(now);
    }

    fn take_tx(&mut self, out: &mut Vec<u8>) {
        while let Some(frame) = self.core.pop_tx() {
            out.extend_from_slice(&frame);
        }
    }

    fn deliver_rx(&mut self, bytes: &[u8], t_us: u64) {
        let now = self.edge_us(t_us);
        self.core.receive(bytes, now);
    }

    fn reboot(&mut self, t_us: u64) -> bool {
        // A new core: numbering from 0, a new hello, nothing queued; the microphone goes on
        // hearing the world, stamped on the restarted clock.
        self.core = Firmware::new(self.info);
        self.booted = false;
        self.boot_t_us = t_us;
        self.boot_edge_us = REBOOT_EPOCH_US;
        self.boot_hop = self.hops_fed;
        if let Some(live) = self.live.as_mut() {
            live.start_us = None;
        }
        true
    }

    fn finished(&mut self) -> bool {
        if let Some(live) = &self.live {
            return live.pcm.is_over();
        }
        !self.looping && self.hops_fed >= self.hops_total()
    }
}
