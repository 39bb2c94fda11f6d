//! Fuzz target: arbitrary bytes into both edge-link decoders.
//!
//! Two paths per input:
//! 1. the bytes as a raw serial stream (resync, COBS, CRC, counters);
//! 2. the bytes as a postcard payload inside a valid frame, so postcard's parsing of hostile
//!    input is explored without the fuzzer having to forge CRCs.
//!
//! Invariants: no panic; counters add up and match the verdicts; byte-wise `push` agrees with
//! `feed`; every decoded message re-encodes within the size limit to a frame that decodes to a
//! message with the same encoding (compared as bytes, since NaN != NaN).
#![no_main]

use avp_protocol::edge_link::{EdgeMsgDecoder, HostMsgDecoder};
use avp_protocol::{encode, Decoder, FrameError};
use avp_protocol_fuzz::Raw;
use libfuzzer_sys::fuzz_target;
use serde::de::DeserializeOwned;
use serde::ser::Serialize;

fuzz_target!(|data: &[u8]| {
    check(EdgeMsgDecoder::new(), data);
    check(HostMsgDecoder::new(), data);
    let mut framed = [0u8; 8192];
    if let Ok(n) = encode(&Raw(data), &mut framed) {
        check(EdgeMsgDecoder::new(), &framed[..n]);
        check(HostMsgDecoder::new(), &framed[..n]);
    }
});

/// Each verdict, with an OK message as its canonical encoding.
type Verdict = Result<Vec<u8>, FrameError>;

fn check<M, const N: usize>(mut dec: Decoder<M, N>, data: &[u8])
where
    M: Serialize + DeserializeOwned,
{
    let mut fed = Vec::new();
    dec.feed(data, |r| fed.push(r.map(|m| reencode::<M, N>(&m))));

    let mut pushed = Decoder::<M, N>::new();
    let by_byte: Vec<Verdict> = data
        .iter()
        .filter_map(|&b| pushed.push(b))
        .map(|r| r.map(|m| reencode::<M, N>(&m)))
        .collect();
    assert_eq!(fed, by_byte, "push and feed disagree");
    assert_eq!(dec.counters(), pushed.counters());

    let c = dec.counters();
    let ok = fed.iter().filter(|r| r.is_ok()).count() as u64;
    assert_eq!(c.frames_ok, ok);
    assert_eq!(c.errors(), fed.len() as u64 - ok);
    let kind = |k: fn(&FrameError) -> bool| {
        fed.iter()
            .filter(|r| r.as_ref().err().is_some_and(k))
            .count() as u64
    };
    assert_eq!(c.oversize, kind(|e| *e == FrameError::Oversize));
    assert_eq!(c.bad_crc, kind(|e| *e == FrameError::BadCrc));
    assert_eq!(
        c.unknown_version,
        kind(|e| matches!(e, FrameError::UnknownVersion(_)))
    );
    assert_eq!(c.bytes_received, data.len() as u64);
    assert_eq!(
        c.delimiters(),
        data.iter().filter(|&&b| b == 0).count() as u64
    );
    assert_eq!(
        c.bytes_received,
        c.bytes_accepted + c.bytes_discarded + c.delimiters() + dec.pending() as u64
    );
    assert!(dec.pending() <= N);
}

/// Re-encodes a decoded message, checks it fits `N` and decodes to the same encoding.
fn reencode<M, const N: usize>(msg: &M) -> Vec<u8>
where
    M: Serialize + DeserializeOwned,
{
    let mut buf = [0u8; 1024];
    let n = encode(msg, &mut buf).expect("a decoded message re-encodes");
    assert!(
        n <= N + 1,
        "re-encoded frame of {n} bytes exceeds the decoder's limit"
    );
    assert!(!buf[..n - 1].contains(&0) && buf[n - 1] == 0);
    let mut again = Decoder::<M, N>::new();
    let mut out = Vec::new();
    again.feed(&buf[..n], |r| {
        out.push(r.expect("re-encoded frame decodes"))
    });
    assert_eq!(out.len(), 1);
    let mut buf2 = [0u8; 1024];
    let n2 = encode(&out[0], &mut buf2).unwrap();
    assert_eq!(
        &buf[..n],
        &buf2[..n2],
        "decode(encode(m)) encodes differently"
    );
    buf[..n].to_vec()
}
