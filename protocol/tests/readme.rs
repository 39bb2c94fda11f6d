//! Keeps the wire examples in `protocol/README.md` identical to what the encoders produce.
//!
//! Regenerate the annotated blocks with
//! `cargo test -p avp-protocol --test readme -- --ignored --nocapture`.
mod common;

use avp_protocol::edge_link::EdgeMsg;
use avp_protocol::framing::CRC32C;
use common::{readme_frame, wire};
use std::fmt::Write;

const README: &str = include_str!("../README.md");

/// The hex bytes of the fenced block after `<!-- readme-test: {name} -->`; text after `#` on
/// each line is annotation.
fn hex_block(name: &str) -> Vec<u8> {
    let marker = format!("<!-- readme-test: {name} -->");
    let start = README
        .find(&marker)
        .unwrap_or_else(|| panic!("README lacks {marker}"));
    let mut lines = README[start..].lines().skip(1);
    assert!(
        lines.next().is_some_and(|l| l.starts_with("```")),
        "{marker} must precede a fence"
    );
    lines
        .take_while(|l| !l.starts_with("```"))
        .flat_map(|l| l.split('#').next().unwrap().split_whitespace())
        .map(|h| u8::from_str_radix(h, 16).unwrap_or_else(|_| panic!("bad hex {h:?} in {name}")))
        .collect()
}

fn example_wire() -> Vec<u8> {
    wire(&EdgeMsg::Frame(readme_frame()))
}

fn example_body() -> Vec<u8> {
    let mut w = example_wire();
    let n = cobs::decode_in_place(&mut w[..]).unwrap();
    w.truncate(n);
    w
}

#[test]
fn readme_wire_example_is_what_the_encoder_produces() {
    assert_eq!(hex_block("wire"), example_wire());
}

#[test]
fn readme_body_example_is_the_cobs_decoded_wire() {
    let body = example_body();
    assert_eq!(hex_block("body"), body);
    let (covered, crc) = body.split_at(body.len() - 4);
    assert_eq!(CRC32C.checksum(covered).to_le_bytes(), crc);
}

#[test]
fn readme_cloud_stream_examples_are_what_the_encoder_produces() {
    use avp_protocol::cloud_stream::{body_len, encode_header, encode_point, CloudBody, HELLO};
    assert_eq!(hex_block("cloud-hello"), HELLO);
    let points = [[0.5, -0.25, 1.0], [0.0, 0.1, 0.75]];
    let mut frame = encode_header(1_000_000, points.len()).unwrap().to_vec();
    for p in points {
        frame.extend_from_slice(&encode_point(p));
    }
    assert_eq!(hex_block("cloud-frame"), frame);
    let n = body_len(frame[..4].try_into().unwrap()).unwrap();
    let body = CloudBody::decode(&frame[4..4 + n]).unwrap();
    assert_eq!(body.t_mono_us, 1_000_000);
    assert!(body.points().eq(points));
}

fn hex(bytes: &[u8]) -> String {
    bytes
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect::<Vec<_>>()
        .join(" ")
}

/// "0x68 + 0x07·2^7" for the varint bytes `e8 07`.
fn varint_note(bytes: &[u8]) -> String {
    let terms: Vec<String> = bytes
        .iter()
        .enumerate()
        .map(|(i, b)| match i {
            0 => format!("0x{:02x}", b & 0x7f),
            _ => format!("0x{:02x}·2^{}", b & 0x7f, 7 * i),
        })
        .collect();
    terms.join(" + ")
}

fn line(out: &mut String, bytes: &[u8], note: &str) {
    writeln!(out, "{:<48}  # {note}", hex(bytes)).unwrap();
}

#[test]
#[ignore = "prints the README blocks"]
fn print_readme_example() {
    let f = readme_frame();
    let body = example_body();
    let mut out = String::new();
    let mut at = 0;
    let mut take = |out: &mut String, n: usize, note: &str| {
        line(out, &body[at..at + n], note);
        at += n;
    };
    take(&mut out, 1, "version byte = 1");
    take(&mut out, 1, "EdgeMsg variant index 1 = Frame (varint)");
    take(
        &mut out,
        2,
        &format!("seq = {} = varint {}", f.seq, varint_note(&body[2..4])),
    );
    let t = varint_note(&body[4..8]);
    take(
        &mut out,
        4,
        &format!("t_edge_us = {} = varint {t}", f.t_edge_us),
    );
    for start in (0..64).step_by(16) {
        let vals: Vec<String> = f.mel[start..start + 16].iter().map(u8::to_string).collect();
        take(
            &mut out,
            16,
            &format!("mel[{start}..{}] = {}", start + 16, vals.join(" ")),
        );
    }
    let s = varint_note(&body[72..74]);
    take(
        &mut out,
        2,
        &format!("onset_strength = {} = varint {s}", f.onset_strength),
    );
    take(&mut out, 1, "onset = true (bool: one byte, 0 or 1)");
    let covered = body.len() - 4;
    let crc = CRC32C.checksum(&body[..covered]);
    take(
        &mut out,
        4,
        &format!("CRC-32C of the {covered} bytes above = 0x{crc:08X}, little-endian"),
    );
    println!("body ({} bytes):\n{out}", body.len());

    let w = example_wire();
    let mut out = String::new();
    let (mut i, mut b) = (0, 0);
    while w[i] != 0 {
        let code = usize::from(w[i]);
        let n = code - 1;
        let zero = match i + code == w.len() - 1 {
            true => "end of frame: no zero".to_string(),
            false => format!("then body[{}] = 00", b + n),
        };
        line(
            &mut out,
            &w[i..=i],
            &format!("COBS code 0x{code:02x}: {n} bytes follow, {zero}"),
        );
        for chunk in w[i + 1..i + code].chunks(16) {
            line(
                &mut out,
                chunk,
                &format!("  body[{b}..{}]", b + chunk.len()),
            );
            b += chunk.len();
        }
        b += 1;
        i += code;
    }
    line(&mut out, &w[i..], "frame delimiter");
    println!("wire ({} bytes):\n{out}", w.len());
}
