//! Framing shared by every avp link, generic over the message type.
//!
//! ```text
//! body  = [version: u8] ‖ postcard(message)
//! frame = COBS(body ‖ CRC-32C(body) as u32 little-endian) ‖ 0x00
//! ```
//!
//! COBS removes every `0x00` from the frame so that `0x00` can only mean "end of frame": a
//! receiver that joins mid-stream, or loses bytes, resynchronises at the next `0x00`. The CRC
//! sits inside the COBS encoding so a corrupted COBS code byte is caught too. Consecutive
//! delimiters (empty frames) are legal idle fill and let a sender force resynchronisation.

use core::marker::PhantomData;

use crc::{Crc, Digest, CRC_32_ISCSI};
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::PROTOCOL_VERSION;

/// CRC-32C (Castagnoli): polynomial 0x1EDC6F41, reflected, init and xorout 0xFFFFFFFF.
///
/// Chosen over CRC-32/ISO-HDLC for its better Hamming distance at these frame lengths; the
/// 1 KiB table is computed at compile time.
pub static CRC32C: Crc<u32> = Crc::<u32>::new(&CRC_32_ISCSI);

/// Bytes of the version prefix.
pub const VERSION_LEN: usize = 1;
/// Bytes of the CRC suffix.
pub const CRC_LEN: usize = 4;
/// The shortest postcard message: a unit enum variant (its index, one byte).
pub const MIN_MESSAGE_LEN: usize = 1;
/// The shortest body a decoder accepts; anything shorter is [`FrameError::Truncated`].
pub const MIN_BODY: usize = VERSION_LEN + MIN_MESSAGE_LEN + CRC_LEN;

/// Body length (version ‖ postcard ‖ CRC, before COBS) of a message whose postcard encoding
/// is at most `max_message` bytes.
pub const fn max_body_len(max_message: usize) -> usize {
    VERSION_LEN + max_message + CRC_LEN
}

/// Worst-case wire length, delimiter included, of a message whose postcard encoding is at
/// most `max_message` bytes: COBS adds one byte per started 254 bytes, then the `0x00`.
pub const fn max_wire_len(max_message: usize) -> usize {
    cobs::max_encoding_length(max_body_len(max_message)) + 1
}

/// Why [`encode`] produced no frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// `out` cannot hold the complete frame; size it with the link's `MAX_WIRE_FRAME`.
    #[error("output buffer too small for the frame")]
    BufferTooSmall,
    /// The message uses a serde feature postcard cannot encode (never for avp's messages).
    #[error("message cannot be serialised with postcard")]
    Unserializable,
}

/// Why a received frame was rejected. Each kind has its own [`DecodeCounters`] field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// More bytes than the decoder's buffer before a delimiter; they were discarded up to the
    /// next `0x00`.
    #[error("frame longer than the receive buffer")]
    Oversize,
    /// The bytes between two delimiters are not valid COBS.
    #[error("invalid COBS encoding")]
    Cobs,
    /// The decoded body is shorter than version + 1-byte message + CRC.
    #[error("frame too short")]
    Truncated,
    /// The CRC-32C does not match: the frame was corrupted on the wire.
    #[error("CRC mismatch")]
    BadCrc,
    /// A CRC-valid frame with a version byte this side does not speak.
    #[error("unknown protocol version {0}")]
    UnknownVersion(u8),
    /// A CRC-valid frame whose message does not parse, or has bytes left over.
    #[error("malformed message")]
    Malformed,
}

/// Encodes `msg` as one complete wire frame, delimiter included, with [`PROTOCOL_VERSION`].
///
/// Returns the number of bytes written to the front of `out`. No allocation and no scratch
/// buffer: postcard, the CRC and COBS run as one streaming pass into `out`.
pub fn encode<M: Serialize + ?Sized>(msg: &M, out: &mut [u8]) -> Result<usize, EncodeError> {
    encode_versioned(PROTOCOL_VERSION, msg, out)
}

/// [`encode`] with an explicit version byte (tests, and peers that bridge versions).
pub fn encode_versioned<M: Serialize + ?Sized>(
    version: u8,
    msg: &M,
    out: &mut [u8],
) -> Result<usize, EncodeError> {
    // Keep the last byte for the delimiter.
    let cobs_room = out
        .len()
        .checked_sub(1)
        .ok_or(EncodeError::BufferTooSmall)?;
    let mut writer = FrameWriter {
        cobs: cobs::CobsEncoder::new(&mut out[..cobs_room]),
        crc: CRC32C.digest(),
    };
    writer.write(&[version])?;
    let len = postcard::serialize_with_flavor(msg, writer).map_err(|e| match e {
        postcard::Error::SerializeBufferFull => EncodeError::BufferTooSmall,
        _ => EncodeError::Unserializable,
    })?;
    // `CobsEncoder::finalize` can report a length past the end of its buffer (a trailing
    // zero leaves a code-byte slot it never checked), so check here rather than trust it.
    if len > cobs_room {
        return Err(EncodeError::BufferTooSmall);
    }
    out[len] = 0;
    Ok(len + 1)
}

/// A postcard flavor that CRCs and COBS-encodes bytes as postcard produces them.
struct FrameWriter<'a> {
    cobs: cobs::CobsEncoder<'a>,
    crc: Digest<'static, u32>,
}

impl FrameWriter<'_> {
    fn write(&mut self, bytes: &[u8]) -> Result<(), EncodeError> {
        self.crc.update(bytes);
        self.cobs
            .push(bytes)
            .map_err(|_| EncodeError::BufferTooSmall)
    }
}

impl postcard::ser_flavors::Flavor for FrameWriter<'_> {
    type Output = usize;

    fn try_push(&mut self, byte: u8) -> postcard::Result<()> {
        self.try_extend(&[byte])
    }

    fn try_extend(&mut self, bytes: &[u8]) -> postcard::Result<()> {
        self.write(bytes)
            .map_err(|_| postcard::Error::SerializeBufferFull)
    }

    fn finalize(self) -> postcard::Result<usize> {
        let Self { mut cobs, crc } = self;
        // The CRC does not cover itself: it goes to COBS only.
        cobs.push(&crc.finalize().to_le_bytes())
            .map_err(|_| postcard::Error::SerializeBufferFull)?;
        Ok(cobs.finalize())
    }
}

/// Decodes one frame: the COBS bytes between two delimiters, without the `0x00`.
///
/// Decodes in place (`frame` is overwritten). Checks, in this order: COBS, length, CRC,
/// version, postcard with no trailing bytes. The CRC is checked before the version so that
/// [`FrameError::UnknownVersion`] is only ever reported for an intact frame.
pub fn decode_frame<M: DeserializeOwned>(frame: &mut [u8], version: u8) -> Result<M, FrameError> {
    let len = cobs::decode_in_place(frame).map_err(|_| FrameError::Cobs)?;
    let body = frame.get(..len).ok_or(FrameError::Cobs)?;
    if body.len() < MIN_BODY {
        return Err(FrameError::Truncated);
    }
    let (covered, crc) = body.split_at(body.len() - CRC_LEN);
    if CRC32C.checksum(covered) != u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]) {
        return Err(FrameError::BadCrc);
    }
    let (&got, message) = covered.split_first().ok_or(FrameError::Truncated)?;
    if got != version {
        return Err(FrameError::UnknownVersion(got));
    }
    match postcard::take_from_bytes::<M>(message) {
        Ok((msg, [])) => Ok(msg),
        _ => Err(FrameError::Malformed),
    }
}

/// What a [`Decoder`] has seen so far. All counts only grow.
///
/// Every `0x00` closes exactly one frame, so at any moment:
/// `bytes_received == bytes_accepted + bytes_discarded + delimiters() + pending()`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecodeCounters {
    /// Every byte pushed, delimiters included.
    pub bytes_received: u64,
    /// Non-delimiter bytes of frames that decoded to a message.
    pub bytes_accepted: u64,
    /// Non-delimiter bytes of rejected frames (oversize bytes count as they arrive).
    pub bytes_discarded: u64,
    /// Frames that decoded to a message.
    pub frames_ok: u64,
    /// Delimiters with nothing before them: idle fill, not an error.
    pub empty_frames: u64,
    /// [`FrameError::Oversize`] frames.
    pub oversize: u64,
    /// [`FrameError::Cobs`] frames.
    pub cobs: u64,
    /// [`FrameError::Truncated`] frames.
    pub truncated: u64,
    /// [`FrameError::BadCrc`] frames.
    pub bad_crc: u64,
    /// [`FrameError::UnknownVersion`] frames.
    pub unknown_version: u64,
    /// [`FrameError::Malformed`] frames.
    pub malformed: u64,
}

impl DecodeCounters {
    /// Rejected frames of every kind.
    pub fn errors(&self) -> u64 {
        self.oversize
            + self.cobs
            + self.truncated
            + self.bad_crc
            + self.unknown_version
            + self.malformed
    }

    /// Non-empty frames closed so far, good or bad.
    pub fn frames(&self) -> u64 {
        self.frames_ok + self.errors()
    }

    /// Delimiters seen so far.
    pub fn delimiters(&self) -> u64 {
        self.frames() + self.empty_frames
    }

    fn count_error(&mut self, error: FrameError) {
        let slot = match error {
            FrameError::Oversize => &mut self.oversize,
            FrameError::Cobs => &mut self.cobs,
            FrameError::Truncated => &mut self.truncated,
            FrameError::BadCrc => &mut self.bad_crc,
            FrameError::UnknownVersion(_) => &mut self.unknown_version,
            FrameError::Malformed => &mut self.malformed,
        };
        *slot += 1;
    }
}

/// Streaming frame decoder over a fixed `N`-byte buffer: accepts frames of up to `N` wire
/// bytes before the delimiter.
///
/// Never panics on any input. A frame is judged when its `0x00` arrives, so each delimiter
/// yields at most one result (none for an empty frame) and anything wrong costs only the
/// frame it is in. An oversize frame too is reported once, at its delimiter; its bytes count
/// in [`DecodeCounters::bytes_discarded`] as they arrive.
#[derive(Debug, Clone)]
pub struct Decoder<M, const N: usize> {
    buf: [u8; N],
    len: usize,
    /// Past `N` bytes in the current frame: dropping bytes until the next delimiter.
    overflowed: bool,
    version: u8,
    counters: DecodeCounters,
    // `fn() -> M`: the decoder produces `M`s but owns none, so it is Send/Sync regardless.
    _msg: PhantomData<fn() -> M>,
}

impl<M: DeserializeOwned, const N: usize> Default for Decoder<M, N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<M: DeserializeOwned, const N: usize> Decoder<M, N> {
    /// A decoder for frames of [`PROTOCOL_VERSION`].
    pub const fn new() -> Self {
        Self::with_version(PROTOCOL_VERSION)
    }

    /// A decoder for frames carrying `version`.
    pub const fn with_version(version: u8) -> Self {
        Self {
            buf: [0; N],
            len: 0,
            overflowed: false,
            version,
            counters: DecodeCounters {
                bytes_received: 0,
                bytes_accepted: 0,
                bytes_discarded: 0,
                frames_ok: 0,
                empty_frames: 0,
                oversize: 0,
                cobs: 0,
                truncated: 0,
                bad_crc: 0,
                unknown_version: 0,
                malformed: 0,
            },
            _msg: PhantomData,
        }
    }

    /// Pushes one received byte; returns the verdict on a frame when `byte` closes one.
    pub fn push(&mut self, byte: u8) -> Option<Result<M, FrameError>> {
        self.counters.bytes_received += 1;
        if byte == 0 {
            return self.close_frame();
        }
        if self.overflowed {
            self.counters.bytes_discarded += 1;
        } else if self.len < N {
            self.buf[self.len] = byte;
            self.len += 1;
        } else {
            // Count what we held plus this byte now, so the counters stay current while a
            // long run without delimiters (a wrong baud rate, say) goes on.
            self.counters.bytes_discarded += self.len as u64 + 1;
            self.len = 0;
            self.overflowed = true;
        }
        None
    }

    /// Pushes every byte of `bytes`, calling `on_msg` with each frame's verdict in order.
    pub fn feed(&mut self, bytes: &[u8], mut on_msg: impl FnMut(Result<M, FrameError>)) {
        for &byte in bytes {
            if let Some(result) = self.push(byte) {
                on_msg(result);
            }
        }
    }

    /// Counters since construction.
    pub fn counters(&self) -> &DecodeCounters {
        &self.counters
    }

    /// Bytes of the current, still open frame held in the buffer.
    pub fn pending(&self) -> usize {
        self.len
    }

    /// Drops the open frame (after reopening a port, say); its bytes count as discarded.
    pub fn reset(&mut self) {
        self.counters.bytes_discarded += self.len as u64;
        self.len = 0;
        // Stay in overflow if we were: the bytes until the next delimiter still belong to the
        // oversize frame, and the delimiter will count it.
    }

    fn close_frame(&mut self) -> Option<Result<M, FrameError>> {
        let len = core::mem::take(&mut self.len);
        if core::mem::take(&mut self.overflowed) {
            self.counters.oversize += 1;
            return Some(Err(FrameError::Oversize));
        }
        if len == 0 {
            self.counters.empty_frames += 1;
            return None;
        }
        let result = decode_frame(&mut self.buf[..len], self.version);
        match &result {
            Ok(_) => {
                self.counters.frames_ok += 1;
                self.counters.bytes_accepted += len as u64;
            }
            Err(e) => {
                self.counters.count_error(*e);
                self.counters.bytes_discarded += len as u64;
            }
        }
        Some(result)
    }
}
