//! Decoding the edge's byte stream into events, with every loss and error counted.
//!
//! Sans I/O: the serial port, a file written with `avp features --wire` and the in-process
//! MCU emulation all feed bytes to the same [`EdgeSession`].
//!
//! A `Hello` may come at any time (after a reconnect, a reboot, a firmware change). One whose
//! [`DspConfig`] differs from the one in use is logged and counted, and its dequantisation
//! applies from the next frame on; frames carry a [`FrameRecord::dsp_epoch`] that counts those
//! changes, so a consumer never mixes frames read two ways in one window. A sequence restart
//! (the edge rebooted) is reported as [`EdgeEvent::Rebooted`] before the frame that shows it.

use avp_protocol::edge_link::{Config, DspConfig, EdgeMsg, EdgeMsgDecoder, Heartbeat, Hello, Pong};
use avp_protocol::{
    DecodeCounters, FrameError, SeqCounters, SeqEvent, SeqTracker, N_MELS, PROTOCOL_VERSION,
};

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
    /// Changes of the edge's [`DspConfig`] before this frame (0 for the first hello's):
    /// frames of different epochs were computed or dequantised differently.
    pub dsp_epoch: u32,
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
    /// The edge's frame numbering restarted: it rebooted (its clock restarted too).
    Rebooted,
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
    /// Hellos whose DSP description differed from the one in use (each started an epoch).
    pub dsp_changes: u64,
    /// Hellos refused because their DSP description cannot dequantise (non-finite values, a
    /// zero onset scale); the previous one stays in use.
    pub bad_hellos: u64,
}

/// Decodes one edge's stream.
pub struct EdgeSession {
    decoder: EdgeMsgDecoder,
    seq: SeqTracker,
    dsp: Option<DspConfig>,
    dsp_epoch: u32,
    frames_before_hello: u64,
    onsets: u64,
    dsp_changes: u64,
    bad_hellos: u64,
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
            dsp_epoch: 0,
            frames_before_hello: 0,
            onsets: 0,
            dsp_changes: 0,
            bad_hellos: 0,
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
            dsp_changes: self.dsp_changes,
            bad_hellos: self.bad_hellos,
        }
    }

    /// Feeds received bytes; calls `on_event` for each complete frame.
    pub fn feed(&mut self, bytes: &[u8], mut on_event: impl FnMut(EdgeEvent)) {
        for &byte in bytes {
            match self.decoder.push(byte) {
                Some(Ok(msg)) => self.accept(msg, &mut on_event),
                Some(Err(e)) => on_event(EdgeEvent::Rejected(e)),
                None => {}
            }
        }
    }

    fn accept(&mut self, msg: EdgeMsg, on_event: &mut impl FnMut(EdgeEvent)) {
        let event = match msg {
            EdgeMsg::Hello(hello) => {
                // Frames of another version never decode, so a hello here speaks ours; the
                // check guards against a firmware that sets the field inconsistently.
                if hello.protocol_version == PROTOCOL_VERSION {
                    self.adopt(&hello.dsp);
                }
                EdgeEvent::Hello(hello)
            }
            EdgeMsg::Frame(frame) => {
                if self.seq.observe(frame.seq) == SeqEvent::Restart {
                    on_event(EdgeEvent::Rebooted);
                }
                let Some(dsp) = &self.dsp else {
                    self.frames_before_hello += 1;
                    return;
                };
                let record = FrameRecord {
                    seq: frame.seq,
                    t_edge_us: frame.t_edge_us,
                    mel_q: frame.mel,
                    mel_db: frame.mel.map(|q| dsp.mel_db(q)),
                    onset_strength: dsp.strength(frame.onset_strength),
                    onset_us: frame.onset.then(|| dsp.onset_time_us(frame.t_edge_us)),
                    dsp_epoch: self.dsp_epoch,
                };
                self.onsets += u64::from(frame.onset);
                EdgeEvent::Frame(record)
            }
            EdgeMsg::Heartbeat(hb) => EdgeEvent::Heartbeat(hb),
            EdgeMsg::Pong(pong) => EdgeEvent::Pong(pong),
            EdgeMsg::ConfigAck(config) => EdgeEvent::ConfigAck(config),
        };
        on_event(event);
    }

    /// Takes a hello's DSP description: the first one, or a different usable one (a new
    /// epoch); an unusable one is refused and the one in use kept.
    fn adopt(&mut self, dsp: &DspConfig) {
        if !usable(dsp) {
            self.bad_hellos += 1;
            tracing::warn!(?dsp, "edge hello with an unusable DSP description ignored");
            return;
        }
        match &self.dsp {
            Some(old) if old == dsp => return,
            Some(old) => {
                self.dsp_changes += 1;
                self.dsp_epoch = self.dsp_epoch.wrapping_add(1);
                tracing::warn!(
                    ?old,
                    new = ?dsp,
                    epoch = self.dsp_epoch,
                    "the edge's DSP changed mid-run: frames from now on are read the new way"
                );
            }
            None => {}
        }
        self.dsp = Some(dsp.clone());
    }
}

/// Whether frames can be dequantised with `dsp` into finite values.
fn usable(dsp: &DspConfig) -> bool {
    let scale = dsp.onset_strength_scale;
    dsp.mel_floor_db.is_finite()
        && dsp.mel_step_db.is_finite()
        && (dsp.mel_floor_db + 255.0 * dsp.mel_step_db).is_finite()
        && scale.is_finite()
        && scale > 0.0
}

impl EdgeSession {
    /// Drops a half-received frame, e.g. after the port was reopened: its bytes belong to a
    /// frame whose end we will never see.
    pub fn resync(&mut self) {
        self.decoder.reset();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use avp_protocol::edge_link::FeatureFrame;
    use avp_protocol::encode;

    fn wire(msg: &EdgeMsg) -> Vec<u8> {
        let mut buf = [0u8; avp_protocol::edge_link::MAX_WIRE_FRAME];
        let n = encode(msg, &mut buf).unwrap();
        buf[..n].to_vec()
    }

    fn hello(dsp: DspConfig) -> EdgeMsg {
        EdgeMsg::Hello(Hello {
            protocol_version: PROTOCOL_VERSION,
            firmware_version: "0.1.0".try_into().unwrap(),
            board: "test".try_into().unwrap(),
            dsp,
        })
    }

    fn frame(seq: u32) -> EdgeMsg {
        EdgeMsg::Frame(FeatureFrame {
            seq,
            t_edge_us: u64::from(seq) * 10_000,
            mel: [10; N_MELS],
            onset_strength: 100,
            onset: false,
        })
    }

    fn frames(session: &mut EdgeSession, msgs: &[EdgeMsg]) -> Vec<EdgeEvent> {
        let mut out = Vec::new();
        for m in msgs {
            session.feed(&wire(m), |e| out.push(e));
        }
        out
    }

    #[test]
    fn a_new_dsp_starts_an_epoch_and_a_bad_one_is_refused() {
        let a = avp_edge::firmware::dsp_config();
        let b = DspConfig {
            mel_step_db: a.mel_step_db * 2.0,
            ..a.clone()
        };
        let bad = DspConfig {
            onset_strength_scale: 0.0,
            ..a.clone()
        };
        let mut s = EdgeSession::new();
        let events = frames(
            &mut s,
            &[
                hello(a.clone()),
                frame(0),
                hello(a.clone()),
                frame(1),
                hello(b.clone()),
                frame(2),
                hello(bad),
                frame(3),
            ],
        );
        let got: Vec<(u32, f32)> = events
            .iter()
            .filter_map(|e| match e {
                EdgeEvent::Frame(f) => Some((f.dsp_epoch, f.mel_db[0])),
                _ => None,
            })
            .collect();
        assert_eq!(
            got,
            [
                (0, a.mel_db(10)),
                (0, a.mel_db(10)),
                (1, b.mel_db(10)),
                (1, b.mel_db(10))
            ]
        );
        let c = s.counters();
        assert_eq!((c.dsp_changes, c.bad_hellos), (1, 1));
    }

    #[test]
    fn a_sequence_restart_is_reported_before_its_frame() {
        let mut s = EdgeSession::new();
        let events = frames(
            &mut s,
            &[
                hello(avp_edge::firmware::dsp_config()),
                frame(500),
                frame(501),
                frame(0),
            ],
        );
        let kinds: Vec<&str> = events
            .iter()
            .map(|e| match e {
                EdgeEvent::Hello(_) => "hello",
                EdgeEvent::Frame(_) => "frame",
                EdgeEvent::Rebooted => "reboot",
                _ => "other",
            })
            .collect();
        assert_eq!(kinds, ["hello", "frame", "frame", "reboot", "frame"]);
    }
}
