//! The fuzzers' seed corpora, `protocol/fuzz/seeds/decoder/` and `seeds/cloud_stream/`: valid
//! wire streams for the fuzzer to mutate, so it starts from real frames instead of having to
//! forge COBS, CRCs and lengths.
//!
//! Regenerate after a protocol change with
//! `cargo test -p avp-protocol --test fuzz_seeds -- --ignored`.
mod common;

use avp_protocol::cloud_stream::{body_len, encode_header, encode_point, CloudBody};
use avp_protocol::edge_link::{EdgeMsgDecoder, HostMsgDecoder};
use common::*;
use std::path::PathBuf;

fn seed_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/decoder")
}

fn cloud_seed_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/cloud_stream")
}

fn cloud_frame(t: u64, points: &[[f32; 3]]) -> Vec<u8> {
    let mut out = encode_header(t, points.len()).unwrap().to_vec();
    for &p in points {
        out.extend_from_slice(&encode_point(p));
    }
    out
}

/// Point-cloud frames: empty, the README's, one with NaN and infinities, and a stream of all.
fn cloud_seeds() -> Vec<(String, Vec<u8>)> {
    let frames = [
        cloud_frame(0, &[]),
        cloud_frame(1_000_000, &[[0.5, -0.25, 1.0], [0.0, 0.1, 0.75]]),
        cloud_frame(
            u64::MAX,
            &[[f32::NAN, f32::INFINITY, -0.0], [f32::MIN, f32::MAX, 1e-40]],
        ),
    ];
    let mut out: Vec<(String, Vec<u8>)> = frames
        .iter()
        .enumerate()
        .map(|(i, f)| (format!("cloud-{i}"), f.clone()))
        .collect();
    out.push(("cloud-stream".into(), frames.concat()));
    out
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
#[ignore = "writes protocol/fuzz/seeds/decoder and seeds/cloud_stream"]
fn write_fuzz_seeds() {
    std::fs::create_dir_all(seed_dir()).unwrap();
    for (name, bytes) in seeds() {
        std::fs::write(seed_dir().join(name), bytes).unwrap();
    }
    std::fs::create_dir_all(cloud_seed_dir()).unwrap();
    for (name, bytes) in cloud_seeds() {
        std::fs::write(cloud_seed_dir().join(name), bytes).unwrap();
    }
}

#[test]
fn cloud_fuzz_seeds_are_current_valid_frames() {
    for (name, bytes) in cloud_seeds() {
        let on_disk = std::fs::read(cloud_seed_dir().join(&name)).unwrap_or_default();
        assert_eq!(
            on_disk, bytes,
            "seed {name} is stale: regenerate (see module docs)"
        );
        let mut rest = &bytes[..];
        let mut frames = 0;
        while !rest.is_empty() {
            let n = body_len(rest[..4].try_into().unwrap()).unwrap();
            CloudBody::decode(&rest[4..4 + n]).unwrap();
            rest = &rest[4 + n..];
            frames += 1;
        }
        assert!(frames >= 1, "{name}");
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
