//! Fuzz target: arbitrary bytes into the authenticated NUC datagram decoder, both directions.
//!
//! Two paths per input:
//! 1. the bytes as a received datagram (COBS, CRC, version, MAC, postcard);
//! 2. the bytes as a message body sealed under the right key, so postcard's parsing of hostile
//!    input behind a valid MAC is explored without the fuzzer having to forge MACs.
//!
//! Invariants: no panic; a datagram under another key never opens; every message that opens
//! re-seals to a datagram that opens to a message with the same encoding (compared as bytes,
//! since NaN != NaN).
#![no_main]

use avp_protocol::nuc_link::auth::{open_with, seal, Direction, MacKey, Psk};
use avp_protocol::nuc_link::{HostToNuc, NucToHost, MAX_DATAGRAM};
use avp_protocol_fuzz::Raw;
use libfuzzer_sys::fuzz_target;
use serde::de::DeserializeOwned;
use serde::ser::Serialize;

fuzz_target!(|data: &[u8]| {
    let psk = Psk::from_bytes([0x42; 32]);
    let keys = Keys {
        hello: psk.hello_key(),
        session: psk.session_key(&[1; 16], &[2; 16]),
        stranger: Psk::from_bytes([0x24; 32]).session_key(&[1; 16], &[2; 16]),
    };
    check::<HostToNuc>(&keys, Direction::HostToNuc, data);
    check::<NucToHost>(&keys, Direction::NucToHost, data);
});

struct Keys {
    hello: MacKey,
    session: MacKey,
    stranger: MacKey,
}

fn check<M: Serialize + DeserializeOwned>(keys: &Keys, dir: Direction, data: &[u8]) {
    let mut received = data.to_vec();
    if let Ok(msg) = open_with::<M>(&mut received, dir, &keys.hello, Some(&keys.session)) {
        round_trip(keys, dir, &msg);
    }
    // Hellos are sealed with the hello key, everything else with the session key (variant 0
    // is the hello in both directions).
    let key = if data.first() == Some(&0) {
        &keys.hello
    } else {
        &keys.session
    };
    let mut sealed = [0u8; 2 * MAX_DATAGRAM];
    let Ok(n) = seal(&Raw(data), dir, key, &mut sealed) else {
        return;
    };
    if data.first() != Some(&0) {
        let mut copy = sealed[..n].to_vec();
        // Refused as unauthenticated, or earlier for its framing (an empty body is truncated).
        let forged = open_with::<M>(&mut copy, dir, &keys.hello, Some(&keys.stranger));
        assert!(
            forged.is_err(),
            "a datagram opened under another session key"
        );
    }
    if let Ok(msg) = open_with::<M>(&mut sealed[..n], dir, &keys.hello, Some(&keys.session)) {
        round_trip(keys, dir, &msg);
    }
}

/// Every message that opens re-seals and opens to the same encoding.
fn round_trip<M: Serialize + DeserializeOwned>(keys: &Keys, dir: Direction, msg: &M) {
    let encoding = postcard::to_allocvec(msg).expect("a decoded message encodes");
    let key = if encoding.first() == Some(&0) {
        &keys.hello
    } else {
        &keys.session
    };
    let mut out = [0u8; 2 * MAX_DATAGRAM];
    let n = seal(msg, dir, key, &mut out).expect("a decoded message fits a datagram");
    let again = open_with::<M>(&mut out[..n], dir, &keys.hello, Some(&keys.session))
        .expect("a re-sealed message opens");
    assert_eq!(
        postcard::to_allocvec(&again).unwrap(),
        encoding,
        "re-sealing changed the message"
    );
}
