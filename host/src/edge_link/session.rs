//! Decoding the edge's byte stream into events, with every loss and error counted.
//!
//! Sans I/O: the serial port, a file written with `avp features --wire` and the in-process
//! MCU emulation all feed bytes to the same [`EdgeSession`].

use avp_protocol::edge_link::{Config, DspConfig, EdgeMsg, EdgeMsgDecoder, Heartbeat, Hello, Pong};
use avp_protocol::{DecodeCounters, FrameError, SeqCounters, SeqTracker, N_MELS, PROTOCOL_VERSION};

/// One feature frame as the policy sees it: dequantised with the edge's own [`DspConfig`].
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRecord {
    /// Edge sequence number.
    pub seq: u32,
    /// Edge time of the frame's first sample, µs.
    pub t_edge_us: u64,
    /// The quantised mel values exactly as on the wire (what datasets store).
    pub mel_q: [u8; N_MELS],
    /// Mel values in dB.
    pub mel_db: [f32; N_MELS],
    /// Onset strength.
    pub onset_strength: f32,
    /// Edge time of the onset this frame flags, µs (already corrected for detector delay).
    pub onset_us: Option<u64>,
}

/// Everything a session can report.
// Frames are nearly every event; boxing them to shrink the rare ones would allocate on the
// 100 Hz path for nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum EdgeEvent {
    /// The edge introduced itself (at boot or on request).
    Hello(Hello),
    /// A feature frame.
    Frame(FrameRecord),
    /// A health report from the edge.
    Heartbeat(Heartbeat),
    /// An answer to a ping.
    Pong(Pong),
    /// The edge confirmed a configuration.
    ConfigAck(Config),
    /// A frame was rejected (it is also counted).
    Rejected(FrameError),
}

/// What the session has counted so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SessionCounters {
    /// Framing-level counts (CRC, COBS, oversize, … errors).
    pub decode: DecodeCounters,
    /// Sequence accounting (lost, duplicate, restarts).
    pub seq: SeqCounters,
    /// Frames dropped because no hello had told us how to read them yet.
    pub frames_before_hello: u64,
    /// Onsets flagged.
    pub onsets: u64,
}

/// Decodes one edge's stream.
pub struct EdgeSession {
    decoder: EdgeMsgDecoder,
    seq: SeqTracker,
    dsp: Option<DspConfig>,
    frames_before_hello: u64,
    onsets: u64,
}

impl Default for EdgeSession {
    fn default() -> Self {
        Self::new()
    }
}

impl EdgeSession {
    /// A session that has not heard a hello yet.
    pub fn new() -> Self {
        Self {
            decoder: EdgeMsgDecoder::new(),
            seq: SeqTracker::new(),
            dsp: None,
            frames_before_hello: 0,
            onsets: 0,
        }
    }

    /// The edge's front-end description, once its hello arrived.
    pub fn dsp(&self) -> Option<&DspConfig> {
        self.dsp.as_ref()
    }

    /// Counters so far.
    pub fn counters(&self) -> SessionCounters {
        SessionCounters {
            decode: *self.decoder.counters(),
            seq: *self.seq.counters(),
            frames_before_hello: self.frames_before_hello,
            onsets: self.onsets,
        }
    }

    /// Feeds received bytes; calls `on_event` for each complete frame.
    pub fn feed(&mut self, bytes: &[u8], mut on_event: impl FnMut(EdgeEvent)) {
        for &byte in bytes {
            let event = match self.decoder.push(byte) {
                Some(Ok(msg)) => self.accept(msg),
                Some(Err(e)) => Some(EdgeEvent::Rejected(e)),
                None => None,
            };
            if let Some(event) = event {
                on_event(event);
            }
        }
    }

    fn accept(&mut self, msg: EdgeMsg) -> Option<EdgeEvent> {
        match msg {
            EdgeMsg::Hello(hello) => {
                // Frames of another version never decode, so a hello here speaks ours; the
                // check guards against a firmware that sets the field inconsistently.
                if hello.protocol_version == PROTOCOL_VERSION {
                    self.dsp = Some(hello.dsp.clone());
                }
                Some(EdgeEvent::Hello(hello))
            }
            EdgeMsg::Frame(frame) => {
                self.seq.observe(frame.seq);
                let Some(dsp) = &self.dsp else {
                    self.frames_before_hello += 1;
                    return None;
                };
                let record = FrameRecord {
                    seq: frame.seq,
                    t_edge_us: frame.t_edge_us,
                    mel_q: frame.mel,
                    mel_db: frame.mel.map(|q| dsp.mel_db(q)),
                    onset_strength: dsp.strength(frame.onset_strength),
                    onset_us: frame.onset.then(|| dsp.onset_time_us(frame.t_edge_us)),
                };
                self.onsets += u64::from(frame.onset);
                Some(EdgeEvent::Frame(record))
            }
            EdgeMsg::Heartbeat(hb) => Some(EdgeEvent::Heartbeat(hb)),
            EdgeMsg::Pong(pong) => Some(EdgeEvent::Pong(pong)),
            EdgeMsg::ConfigAck(config) => Some(EdgeEvent::ConfigAck(config)),
        }
    }
}

impl EdgeSession {
    /// Drops a half-received frame, e.g. after the port was reopened: its bytes belong to a
    /// frame whose end we will never see.
    pub fn resync(&mut self) {
        self.decoder.reset();
    }
}
