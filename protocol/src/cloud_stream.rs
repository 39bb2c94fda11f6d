//! The point-cloud stream from the bench's simulator (a separate process) to the host's
//! `avp run` over TCP: the hello and the frames (README section 12). No postcard, COBS or CRC:
//! TCP already delivers the bytes in order and intact, so a frame is a length and a body.
//!
//! ```text
//! u32  length   bytes after this field: 12 + 12·n
//! u64  t_us     capture time, CLOCK_MONOTONIC µs
//! u32  n        points (at most MAX_POINTS)
//! n × (f32 x, f32 y, f32 z)   metres
//! ```
//!
//! Everything little endian. The socket and the clock conversions live in the host
//! (`avp_host::run::cloud_stream`); this module is the byte format, decoded in place.
//!
//! ```
//! use avp_protocol::cloud_stream::{encode_header, encode_point, body_len, CloudBody};
//!
//! let mut wire = encode_header(1_000, 1).unwrap().to_vec();
//! wire.extend_from_slice(&encode_point([0.5, -0.25, 1.0]));
//! let n = body_len(wire[..4].try_into().unwrap()).unwrap();
//! let body = CloudBody::decode(&wire[4..4 + n]).unwrap();
//! assert_eq!(body.t_mono_us, 1_000);
//! assert!(body.points().eq([[0.5, -0.25, 1.0]]));
//! ```

/// What the server sends first: the name, then the version (1).
pub const HELLO: [u8; 8] = *b"AVPCLD\x00\x01";
/// The largest cloud a frame may carry (a 1280×720 depth image, every pixel a point).
pub const MAX_POINTS: u32 = 1280 * 720;
/// The port the host connects to by default.
pub const DEFAULT_PORT: u16 = 47_900;
/// The length field.
pub const LENGTH_BYTES: usize = 4;
/// The body's fixed part: `t_us` and `n`.
pub const BODY_HEADER_BYTES: usize = 12;
/// One point: three `f32`.
pub const POINT_BYTES: usize = 12;
/// [`LENGTH_BYTES`] + [`BODY_HEADER_BYTES`]: what [`encode_header`] writes.
pub const HEADER_BYTES: usize = LENGTH_BYTES + BODY_HEADER_BYTES;
/// The longest body a valid length field announces.
pub const MAX_BODY_BYTES: usize = BODY_HEADER_BYTES + POINT_BYTES * MAX_POINTS as usize;

/// A frame that cannot be right.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CloudFrameError {
    /// The length field is not `12 + 12·n` for some `n` ≤ [`MAX_POINTS`].
    #[error("length {0}")]
    BadLength(u32),
    /// The body's point count disagrees with its length.
    #[error("{n} points in {len} bytes")]
    CountMismatch {
        /// The count field.
        n: u32,
        /// The body's length.
        len: usize,
    },
    /// More points than [`MAX_POINTS`] to send.
    #[error("{0} points exceed the limit of {MAX_POINTS}")]
    TooManyPoints(usize),
}

/// The body length a frame's length field announces, checked before any body is read (so a
/// hostile length never makes the reader allocate more than [`MAX_BODY_BYTES`]).
pub fn body_len(length: [u8; LENGTH_BYTES]) -> Result<usize, CloudFrameError> {
    let len = u32::from_le_bytes(length);
    let points = (len as usize).checked_sub(BODY_HEADER_BYTES);
    match points {
        Some(p) if p % POINT_BYTES == 0 && p / POINT_BYTES <= MAX_POINTS as usize => {
            Ok(len as usize)
        }
        _ => Err(CloudFrameError::BadLength(len)),
    }
}

/// A frame body, decoded in place.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CloudBody<'a> {
    /// Capture time, `CLOCK_MONOTONIC` µs.
    pub t_mono_us: u64,
    points: &'a [u8],
}

impl<'a> CloudBody<'a> {
    /// Checks a whole body (the bytes after the length field).
    pub fn decode(body: &'a [u8]) -> Result<Self, CloudFrameError> {
        let (header, points) =
            body.split_first_chunk::<BODY_HEADER_BYTES>()
                .ok_or(CloudFrameError::BadLength(
                    u32::try_from(body.len()).unwrap_or(u32::MAX),
                ))?;
        // Fixed-size slices of a 12-byte array: the conversions cannot fail.
        let t_mono_us = u64::from_le_bytes(header[..8].try_into().unwrap_or_default());
        let n = u32::from_le_bytes(header[8..].try_into().unwrap_or_default());
        if n > MAX_POINTS || points.len() != n as usize * POINT_BYTES {
            return Err(CloudFrameError::CountMismatch { n, len: body.len() });
        }
        Ok(Self { t_mono_us, points })
    }

    /// The number of points.
    pub fn len(&self) -> usize {
        self.points.len() / POINT_BYTES
    }

    /// True for a cloud without points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The points, metres, bit for bit as sent.
    pub fn points(&self) -> impl ExactSizeIterator<Item = [f32; 3]> + 'a {
        self.points.chunks_exact(POINT_BYTES).map(|p| {
            let f = |i: usize| f32::from_le_bytes([p[i], p[i + 1], p[i + 2], p[i + 3]]);
            [f(0), f(4), f(8)]
        })
    }
}

/// The length field and the body's fixed part of a frame of `n` points; the points follow,
/// each [`encode_point`].
pub fn encode_header(t_mono_us: u64, n: usize) -> Result<[u8; HEADER_BYTES], CloudFrameError> {
    let count = u32::try_from(n)
        .ok()
        .filter(|&c| c <= MAX_POINTS)
        .ok_or(CloudFrameError::TooManyPoints(n))?;
    let len = (BODY_HEADER_BYTES + POINT_BYTES * n) as u32;
    let mut out = [0u8; HEADER_BYTES];
    out[..4].copy_from_slice(&len.to_le_bytes());
    out[4..12].copy_from_slice(&t_mono_us.to_le_bytes());
    out[12..].copy_from_slice(&count.to_le_bytes());
    Ok(out)
}

/// One point on the wire.
pub fn encode_point(p: [f32; 3]) -> [u8; POINT_BYTES] {
    let mut out = [0u8; POINT_BYTES];
    for (chunk, v) in out.chunks_exact_mut(4).zip(p) {
        chunk.copy_from_slice(&v.to_le_bytes());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lengths_are_checked_before_any_body() {
        assert_eq!(body_len(12u32.to_le_bytes()), Ok(12));
        assert_eq!(body_len(36u32.to_le_bytes()), Ok(36));
        for bad in [
            0,
            11,
            13,
            35,
            u32::MAX,
            (MAX_BODY_BYTES + POINT_BYTES) as u32,
        ] {
            assert_eq!(
                body_len(bad.to_le_bytes()),
                Err(CloudFrameError::BadLength(bad))
            );
        }
        assert_eq!(
            body_len((MAX_BODY_BYTES as u32).to_le_bytes()),
            Ok(MAX_BODY_BYTES)
        );
    }

    #[test]
    fn a_body_decodes_in_place_or_is_refused() {
        let mut frame = encode_header(7, 2).unwrap().to_vec();
        frame.extend_from_slice(&encode_point([0.1, -0.2, 0.3]));
        frame.extend_from_slice(&encode_point([1.0, f32::NAN, -0.0]));
        let body = CloudBody::decode(&frame[4..]).unwrap();
        assert_eq!((body.t_mono_us, body.len()), (7, 2));
        let mut pts = body.points();
        assert_eq!(pts.next(), Some([0.1, -0.2, 0.3]));
        let p = pts.next().unwrap();
        assert!(p[1].is_nan() && p[2].to_bits() == (-0.0f32).to_bits());
        assert_eq!(pts.next(), None);
        assert_eq!(
            CloudBody::decode(&frame[4..frame.len() - 12]),
            Err(CloudFrameError::CountMismatch { n: 2, len: 24 })
        );
        assert_eq!(
            CloudBody::decode(&frame[4..10]),
            Err(CloudFrameError::BadLength(6))
        );
        assert_eq!(
            encode_header(0, MAX_POINTS as usize + 1),
            Err(CloudFrameError::TooManyPoints(MAX_POINTS as usize + 1))
        );
    }
}
