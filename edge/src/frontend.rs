//! The per-hop pipeline: framing, log-Mel, onset detection and quantisation.
//!
//! Timing contract: hops are numbered j = 0, 1, 2, … and hop j holds samples
//! [160·j, 160·j + 160). Frame k covers samples [160·k, 160·k + 512) (no centring), so it is
//! complete once hop k + 3 has arrived (160·(k + 4) = 160·k + 640 ≥ 160·k + 512, while hop
//! k + 2 ends at 160·k + 480 < 160·k + 512). [`FrontEnd::push_hop`] therefore returns `None`
//! for hops 0, 1 and 2 and frame k = j − 3 for every hop j ≥ 3; the last 128 samples of hop j
//! wait for the next frame. `t_us` of frame k is the time of its first sample, 10 000·k µs.

use crate::mel::MelSpectrum;
use crate::onset::{OnsetDetector, ONSET_TIME_CORRECTION_US};
use crate::profile::{Stage, StageTimer};
use crate::quant::{onset_strength_to_u16, quantise};
use crate::{FRAME_LEN, HOP_LEN, HOP_US, N_MELS};

/// Hops that make up the buffered audio: frame k plus the 128 samples after it.
const HOPS_BUFFERED: usize = 4;
/// Samples kept: the newest four hops (640 ≥ 512 + 128).
const BUF_LEN: usize = HOPS_BUFFERED * HOP_LEN;

/// Everything the front end produces for one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Features {
    /// Frame number k (wraps after 2^32 frames, ~1.4 years).
    pub index: u32,
    /// Time of the frame's first sample, 160·k / 16 000 s, in µs.
    pub t_us: u64,
    /// Log-Mel spectrum in dB (floor −100 dB), before quantisation.
    pub mel_db: [f32; N_MELS],
    /// `mel_db` quantised with [`quantise`].
    pub mel_q: [u8; N_MELS],
    /// Onset strength of this frame: mean positive dB rise over the bands.
    pub onset_strength: f32,
    /// `onset_strength` encoded for the wire ([`onset_strength_to_u16`]).
    pub onset_strength_q: u16,
    /// An onset was detected; its time is [`Features::onset_time_us`].
    pub onset: bool,
}

impl Features {
    /// The onset's time in µs when this frame carries an onset flag: `t_us` plus
    /// [`ONSET_TIME_CORRECTION_US`], clamped at 0.
    pub fn onset_time_us(&self) -> Option<u64> {
        self.onset.then(|| onset_time_us(self.t_us))
    }
}

/// Onset time for a flag raised on the frame starting at `t_us`.
pub fn onset_time_us(t_us: u64) -> u64 {
    t_us.saturating_add_signed(i64::from(ONSET_TIME_CORRECTION_US))
}

/// The streaming front end: push 10 ms hops of 16 kHz PCM, get one [`Features`] per hop once
/// the first frame is complete. Fixed size (see `size_of::<FrontEnd>()`), no heap.
#[derive(Clone)]
pub struct FrontEnd {
    /// The newest `BUF_LEN` samples, oldest first; frame k is the first 512 of them.
    samples: [i16; BUF_LEN],
    /// Hops received so far, saturating at `HOPS_BUFFERED` (only "is the buffer full" matters).
    hops_filled: usize,
    /// Number of the next frame to emit.
    next_frame: u64,
    spectrum: MelSpectrum,
    onset: OnsetDetector,
}

impl Default for FrontEnd {
    fn default() -> Self {
        Self::new()
    }
}

impl FrontEnd {
    /// A front end at the start of a stream (sample 0 is the first sample of the next hop).
    pub const fn new() -> Self {
        Self {
            samples: [0; BUF_LEN],
            hops_filled: 0,
            next_frame: 0,
            spectrum: MelSpectrum::new(),
            onset: OnsetDetector::new(),
        }
    }

    /// Takes the next hop of 160 samples; returns frame k = j − 3 after hop j ≥ 3, `None`
    /// before (see the module docs for the exact timing).
    pub fn push_hop(&mut self, hop: &[i16; HOP_LEN]) -> Option<Features> {
        self.push_hop_timed(hop, &mut ())
    }

    /// [`FrontEnd::push_hop`], reporting the end of each stage to `timer`.
    pub fn push_hop_timed(
        &mut self,
        hop: &[i16; HOP_LEN],
        timer: &mut impl StageTimer,
    ) -> Option<Features> {
        self.append(hop);
        if self.hops_filled < HOPS_BUFFERED {
            return None;
        }
        Some(self.analyse_frame(timer))
    }

    /// Shifts the buffer by one hop and appends `hop` at the end.
    fn append(&mut self, hop: &[i16; HOP_LEN]) {
        self.samples.copy_within(HOP_LEN.., 0);
        let (_, newest) = self.samples.split_at_mut(BUF_LEN - HOP_LEN);
        newest.copy_from_slice(hop);
        if self.hops_filled < HOPS_BUFFERED {
            self.hops_filled += 1;
        }
    }

    /// Computes the features of the frame at the start of the buffer.
    fn analyse_frame(&mut self, timer: &mut impl StageTimer) -> Features {
        let k = self.next_frame;
        self.next_frame = k.wrapping_add(1);
        let mut mel_db = [0.0f32; N_MELS];
        self.spectrum
            .compute_timed(frame_of(&self.samples), &mut mel_db, timer);
        let decision = self.onset.push(&mel_db);
        timer.end(Stage::Onset);
        let mut mel_q = [0u8; N_MELS];
        for (q, &db) in mel_q.iter_mut().zip(mel_db.iter()) {
            *q = quantise(db);
        }
        timer.end(Stage::Quantise);
        Features {
            index: k as u32,
            t_us: k.wrapping_mul(HOP_US),
            mel_db,
            mel_q,
            onset_strength: decision.strength,
            onset_strength_q: onset_strength_to_u16(decision.strength),
            onset: decision.onset,
        }
    }

    /// The onset detector, for run-time configuration.
    pub fn onset_mut(&mut self) -> &mut OnsetDetector {
        &mut self.onset
    }

    /// Number of frames emitted so far.
    pub fn frames_emitted(&self) -> u64 {
        self.next_frame
    }
}

/// The current frame: the oldest 512 buffered samples.
fn frame_of(samples: &[i16; BUF_LEN]) -> &[i16; FRAME_LEN] {
    const SILENCE: [i16; FRAME_LEN] = [0; FRAME_LEN];
    // Always `Some` (BUF_LEN > FRAME_LEN); the fallback only keeps the code panic-free.
    samples.first_chunk::<FRAME_LEN>().unwrap_or(&SILENCE)
}
