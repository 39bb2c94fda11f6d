//! The fuzzer's seed corpus, `protocol/fuzz/seeds/decoder/`: valid wire streams for the
//! fuzzer to mutate, so it starts from real frames instead of having to forge COBS and CRCs.
//!
//! Regenerate after a protocol change with
//! `cargo test -p avp-protocol --test fuzz_seeds -- --ignored`.
mod common;

use avp_protocol::edge_link::{EdgeMsgDecoder, HostMsgDecoder};
use common::*;
use std::path::PathBuf;

fn seed_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/decoder")
}

fn seeds() -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for (i, m) in edge_samples().iter().enumerate() {
        out.push((format!("edge-{i}"), wire(m)));
    }
    for (i, m) in host_samples().iter().enumerate() {
        out.push((format!("host-{i}"), wire(m)));
    }
    let all_edge: Vec<u8> = edge_samples().iter().flat_map(wire).collect();
    out.push(("edge-stream".into(), all_edge));
    out
}

#[test]
#[ignore = "writes protocol/fuzz/seeds/decoder"]
fn write_fuzz_seeds() {
    std::fs::create_dir_all(seed_dir()).unwrap();
    for (name, bytes) in seeds() {
        std::fs::write(seed_dir().join(name), bytes).unwrap();
    }
}

#[test]
fn fuzz_seeds_are_current_valid_frames() {
    for (name, bytes) in seeds() {
        let on_disk = std::fs::read(seed_dir().join(&name)).unwrap_or_default();
        assert_eq!(
            on_disk, bytes,
            "seed {name} is stale: regenerate (see module docs)"
        );
        // Each seed is all-valid for the decoder of its direction.
        let (ok, errors) = if name.starts_with("edge") {
            let mut dec = EdgeMsgDecoder::new();
            dec.feed(&bytes, |_| {});
            (dec.counters().frames_ok, dec.counters().errors())
        } else {
            let mut dec = HostMsgDecoder::new();
            dec.feed(&bytes, |_| {});
            (dec.counters().frames_ok, dec.counters().errors())
        };
        assert!(ok >= 1 && errors == 0, "{name}: {ok} ok, {errors} errors");
    }
}
