//! Fuzz target: arbitrary bytes into the point-cloud stream's decoder
//! (`avp_protocol::cloud_stream`), the way the host reads a TCP stream.
//!
//! Two paths per input:
//! 1. the bytes as a raw stream: length fields checked before any body is taken, frames read
//!    until the bytes run out or one is refused (the host then reconnects);
//! 2. the bytes as a body inside a valid frame: the first 8 bytes are `t_us`, the point count
//!    is set to what the rest holds, so the point decoder is reached for every input.
//!
//! Invariants: no panic; a length is accepted only if it is 12 + 12·n with n ≤ MAX_POINTS; a
//! decoded cloud has that many points and re-encodes to exactly the bytes it came from (bit
//! for bit, NaN included); a valid frame always decodes.
#![no_main]

use avp_protocol::cloud_stream::{
    body_len, encode_header, encode_point, CloudBody, CloudFrameError, BODY_HEADER_BYTES,
    LENGTH_BYTES, MAX_BODY_BYTES, MAX_POINTS, POINT_BYTES,
};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    stream(data);
    wrapped(data);
});

fn stream(mut rest: &[u8]) {
    while let Some((length, after)) = rest.split_first_chunk::<LENGTH_BYTES>() {
        let Ok(n) = body_len(*length) else {
            let len = u32::from_le_bytes(*length) as usize;
            assert!(
                len < BODY_HEADER_BYTES
                    || (len - BODY_HEADER_BYTES) % POINT_BYTES != 0
                    || len > MAX_BODY_BYTES,
                "length {len} refused"
            );
            return;
        };
        assert!(n >= BODY_HEADER_BYTES && n <= MAX_BODY_BYTES);
        let Some(body) = after.get(..n) else {
            return; // the stream ends inside a frame
        };
        match CloudBody::decode(body) {
            Ok(cloud) => check(&rest[..LENGTH_BYTES + n], &cloud),
            Err(CloudFrameError::CountMismatch { n: count, len }) => {
                assert_eq!(len, n);
                assert_ne!(BODY_HEADER_BYTES + POINT_BYTES * count as usize, n);
                return;
            }
            Err(e) => panic!("a body of a valid length refused as {e:?}"),
        }
        rest = &after[n..];
    }
}

fn wrapped(data: &[u8]) {
    let t = data
        .get(..8)
        .map_or(0, |t| u64::from_le_bytes(t.try_into().unwrap()));
    let points = data.get(8..).unwrap_or_default();
    let n = (points.len() / POINT_BYTES).min(MAX_POINTS as usize);
    let mut frame = encode_header(t, n)
        .expect("n is within MAX_POINTS")
        .to_vec();
    frame.extend_from_slice(&points[..n * POINT_BYTES]);
    let len = body_len(frame[..LENGTH_BYTES].try_into().unwrap()).expect("a valid length");
    assert_eq!(len, frame.len() - LENGTH_BYTES);
    let cloud = CloudBody::decode(&frame[LENGTH_BYTES..]).expect("a valid frame decodes");
    assert_eq!(cloud.t_mono_us, t);
    check(&frame, &cloud);
}

/// A decoded cloud re-encodes to the frame it came from.
fn check(frame: &[u8], cloud: &CloudBody) {
    let n = cloud.len();
    assert!(n <= MAX_POINTS as usize);
    assert_eq!(cloud.points().len(), n);
    assert_eq!(
        frame.len(),
        LENGTH_BYTES + BODY_HEADER_BYTES + POINT_BYTES * n
    );
    let mut again = encode_header(cloud.t_mono_us, n)
        .expect("a decoded cloud is within MAX_POINTS")
        .to_vec();
    for p in cloud.points() {
        again.extend_from_slice(&encode_point(p));
    }
    assert_eq!(again, frame, "decode then encode changed the bytes");
}
