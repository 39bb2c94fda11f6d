//! Example-based tests of the framing, the decoder and the edge-link sizes.
mod common;

use avp_protocol::edge_link::*;
use avp_protocol::framing::{max_wire_len, CRC32C, MIN_BODY};
use avp_protocol::*;
use common::*;
use heapless::String;

/// A wire frame around an arbitrary body, with a correct CRC: for frames `encode` won't make.
fn frame_from_body(body: &[u8]) -> Vec<u8> {
    let mut raw = body.to_vec();
    raw.extend_from_slice(&CRC32C.checksum(body).to_le_bytes());
    cobs_frame(&raw)
}

/// COBS plus delimiter around raw bytes (no CRC added).
fn cobs_frame(raw: &[u8]) -> Vec<u8> {
    let mut out = vec![0; cobs::max_encoding_length(raw.len()) + 1];
    let n = cobs::encode(raw, &mut out);
    out.truncate(n + 1);
    out
}

fn decode_all<M: serde::de::DeserializeOwned, const N: usize>(
    dec: &mut Decoder<M, N>,
    bytes: &[u8],
) -> Vec<Result<M, FrameError>> {
    let mut got = Vec::new();
    dec.feed(bytes, |r| got.push(r));
    got
}

fn assert_counters_add_up<M: serde::de::DeserializeOwned, const N: usize>(dec: &Decoder<M, N>) {
    let c = dec.counters();
    assert_eq!(
        c.bytes_received,
        c.bytes_accepted + c.bytes_discarded + c.delimiters() + dec.pending() as u64,
        "{c:?}"
    );
}

#[test]
fn crc_is_crc32c_with_the_standard_check_value() {
    assert_eq!(CRC32C.checksum(b"123456789"), 0xE306_9283);
}

#[test]
fn typical_feature_frame_is_81_bytes_on_the_wire() {
    let frame = wire(&EdgeMsg::Frame(readme_frame()));
    assert_eq!(frame.len(), 81);
    // 100 frames/s must fit a 115 200 baud 8N1 UART (11 520 bytes/s) with room to spare.
    assert!(100 * frame.len() < 11_520 * 3 / 4);
}

#[test]
fn frame_size_grows_with_uptime_as_the_readme_table_says() {
    // (seq, wire bytes) at 100 frames/s, so t_edge_us = seq · 10 ms.
    let rows = [
        (1_000, 81),
        (20_000, 82),
        (1_000_000, 83),
        (3_000_000, 84),
        (100_000_000, 85),
        (300_000_000, 86),
        (1_000_000_000, 87),
    ];
    for (seq, bytes) in rows {
        let f = FeatureFrame {
            seq,
            t_edge_us: u64::from(seq) * 10_000,
            ..readme_frame()
        };
        assert_eq!(wire(&EdgeMsg::Frame(f)).len(), bytes, "seq {seq}");
    }
}

#[test]
fn max_sizes_are_exactly_the_worst_case_messages() {
    let worst_frame = EdgeMsg::Frame(FeatureFrame {
        seq: u32::MAX,
        t_edge_us: u64::MAX,
        mel: [0xFF; N_MELS],
        onset_strength: u16::MAX,
        onset: true,
    });
    assert_eq!(
        postcard::to_slice(&worst_frame, &mut [0; 256])
            .unwrap()
            .len(),
        EDGE_MSG_MAX_SIZE
    );
    let worst_ping = HostMsg::Ping(Ping {
        id: u32::MAX,
        t_host_us: u64::MAX,
    });
    assert_eq!(
        postcard::to_slice(&worst_ping, &mut [0; 256])
            .unwrap()
            .len(),
        HOST_MSG_MAX_SIZE
    );
    assert_eq!(wire(&worst_frame).len(), EDGE_MSG_MAX_WIRE);
    assert_eq!(wire(&worst_ping).len(), HOST_MSG_MAX_WIRE);
    assert_eq!((MAX_BODY, MAX_WIRE_FRAME), (89, 91));
    assert_eq!(HOST_MSG_MAX_WIRE, 23);
}

#[test]
fn widest_encodings_match_the_readme_tables() {
    let full = |n: usize| "é".repeat(n); // 2 bytes each: strings full to capacity
    let hello = Hello {
        protocol_version: u8::MAX,
        firmware_version: String::try_from(full(8).as_str()).unwrap(),
        board: String::try_from(full(12).as_str()).unwrap(),
        dsp: DspConfig {
            sample_rate_hz: u32::MAX,
            frame_len: u16::MAX,
            hop_len: u16::MAX,
            onset_offset_us: i32::MIN,
            ..dsp()
        },
    };
    let m32 = u32::MAX;
    let m64 = u64::MAX;
    let m16 = u16::MAX;
    let widest_config = Config {
        heartbeat_interval_ms: m16,
        onset_threshold: m16,
        onset_refractory_ms: m16,
    };
    let edge = [
        (EdgeMsg::Hello(hello), 81),
        (
            EdgeMsg::Heartbeat(Heartbeat {
                t_edge_us: m64,
                frames_sent: m32,
                frames_dropped: m32,
                audio_blocks_dropped: m32,
                host_rx_errors: m32,
                cost_per_hop_mean: m32,
                cost_per_hop_max: m32,
                cost_unit: CostUnit::Instructions,
            }),
            42,
        ),
        (
            EdgeMsg::Pong(Pong {
                id: m32,
                t_host_us: m64,
                t_edge_rx_us: m64,
                t_edge_tx_us: m64,
            }),
            36,
        ),
        (EdgeMsg::ConfigAck(widest_config.clone()), 10),
    ];
    for (msg, widest) in &edge {
        assert_eq!(size(msg), *widest, "{msg:?}");
        assert!(wire(msg).len() <= EDGE_MSG_MAX_WIRE);
    }
    assert_eq!(size(&HostMsg::Configure(widest_config)), 10);
    for msg in [
        HostMsg::StartStreaming,
        HostMsg::StopStreaming,
        HostMsg::RequestHello,
    ] {
        assert_eq!(size(&msg), 1);
    }
}

/// postcard's encoded size of a message.
fn size<T: serde::Serialize>(msg: &T) -> usize {
    postcard::experimental::serialized_size(msg).unwrap()
}

#[test]
fn encode_fails_cleanly_on_every_short_buffer() {
    for msg in edge_samples() {
        let need = wire(&msg).len();
        for len in 0..need {
            let mut out = vec![0xAA; len];
            assert_eq!(
                encode(&msg, &mut out),
                Err(EncodeError::BufferTooSmall),
                "len {len}"
            );
        }
        assert_eq!(encode(&msg, &mut vec![0; need]), Ok(need));
    }
}

#[test]
fn every_sample_round_trips_through_the_stream_decoder() {
    let mut edge = EdgeMsgDecoder::new();
    for msg in edge_samples() {
        assert_eq!(decode_all(&mut edge, &wire(&msg)), vec![Ok(msg)]);
    }
    let mut host = HostMsgDecoder::new();
    for msg in host_samples() {
        assert_eq!(decode_all(&mut host, &wire(&msg)), vec![Ok(msg)]);
    }
    assert_eq!(edge.counters().frames_ok, 5);
    assert_eq!(edge.counters().errors(), 0);
    assert_counters_add_up(&edge);
}

#[test]
fn wire_frames_contain_no_zero_before_the_delimiter() {
    let frame = wire(&EdgeMsg::Frame(readme_frame()));
    assert_eq!(frame.last(), Some(&0));
    assert!(!frame[..frame.len() - 1].contains(&0));
}

#[test]
fn empty_frames_are_idle_fill_not_errors() {
    let mut dec = EdgeMsgDecoder::new();
    let mut bytes = vec![0, 0, 0];
    bytes.extend(wire(&EdgeMsg::ConfigAck(config())));
    bytes.extend([0, 0]);
    assert_eq!(
        decode_all(&mut dec, &bytes),
        vec![Ok(EdgeMsg::ConfigAck(config()))]
    );
    assert_eq!(dec.counters().empty_frames, 5);
    assert_eq!(dec.counters().errors(), 0);
    assert_counters_add_up(&dec);
}

#[test]
fn each_error_kind_is_reported_and_counted() {
    let mut dec = EdgeMsgDecoder::new();
    let cases: Vec<(Vec<u8>, FrameError)> = vec![
        // Code byte 5 promises 4 more bytes; only 1 follows.
        (vec![5, 1, 0], FrameError::Cobs),
        // Version only: 5 bytes with the CRC, one short of the minimum.
        (frame_from_body(&[1]), FrameError::Truncated),
        // A tag with its payload missing.
        (frame_from_body(&[1, 4]), FrameError::Malformed),
        (
            cobs_frame(&[1, 4, 1, 2, 3, 0xDE, 0xAD, 0xBE, 0xEF]),
            FrameError::BadCrc,
        ),
        (
            {
                let mut out = [0; 128];
                let n = encode_versioned(2, &EdgeMsg::ConfigAck(config()), &mut out).unwrap();
                out[..n].to_vec()
            },
            FrameError::UnknownVersion(2),
        ),
        // Variant 9 does not exist.
        (frame_from_body(&[1, 9]), FrameError::Malformed),
        // A valid message followed by a stray byte.
        (wire(&(HostMsg::StartStreaming, 7u8)), FrameError::Malformed),
        (
            vec![0x55; 200].into_iter().chain([0]).collect(),
            FrameError::Oversize,
        ),
    ];
    for (bytes, want) in &cases {
        assert_eq!(
            decode_all(&mut dec, bytes),
            vec![Err(*want)],
            "{bytes:02x?}"
        );
    }
    let c = *dec.counters();
    assert_eq!(
        (
            c.cobs,
            c.truncated,
            c.bad_crc,
            c.unknown_version,
            c.malformed,
            c.oversize,
            c.frames_ok
        ),
        (1, 1, 1, 1, 3, 1, 0)
    );
    assert_eq!(
        c.bytes_discarded,
        cases.iter().map(|(b, _)| b.len() as u64 - 1).sum::<u64>()
    );
    assert_counters_add_up(&dec);
}

#[test]
fn host_message_is_not_an_edge_message() {
    // Configure(Config) has the same shape as ConfigAck(Config) but a different index; a
    // Ping payload does not parse as a Hello.
    let mut dec = EdgeMsgDecoder::new();
    let got = decode_all(
        &mut dec,
        &wire(&HostMsg::Ping(Ping {
            id: 1,
            t_host_us: 2,
        })),
    );
    assert_eq!(got, vec![Err(FrameError::Malformed)]);
}

#[test]
fn oversize_discards_until_the_next_delimiter_then_resyncs() {
    let mut dec = HostMsgDecoder::new();
    let mut bytes = vec![0x11; HOST_MSG_MAX_WIRE + 50];
    bytes.push(0);
    bytes.extend(wire(&HostMsg::RequestHello));
    let got = decode_all(&mut dec, &bytes);
    assert_eq!(
        got,
        vec![Err(FrameError::Oversize), Ok(HostMsg::RequestHello)]
    );
    assert_eq!(
        dec.counters().bytes_discarded,
        HOST_MSG_MAX_WIRE as u64 + 50
    );
    assert_counters_add_up(&dec);
}

#[test]
fn a_frame_of_exactly_n_bytes_fits_and_one_more_does_not() {
    let frame = wire(&HostMsg::Ping(Ping {
        id: u32::MAX,
        t_host_us: u64::MAX,
    }));
    let n = frame.len() - 1;
    let mut exact = Decoder::<HostMsg, 22>::new();
    assert_eq!(n, 22);
    assert!(matches!(decode_all(&mut exact, &frame)[..], [Ok(_)]));
    let mut short = Decoder::<HostMsg, 21>::new();
    assert_eq!(
        decode_all(&mut short, &frame),
        vec![Err(FrameError::Oversize)]
    );
}

#[test]
fn joining_mid_frame_costs_one_frame_only() {
    let msgs = edge_samples();
    let mut stream = Vec::new();
    for m in &msgs {
        stream.extend(wire(m));
    }
    // Start in the middle of the first frame.
    let mut dec = EdgeMsgDecoder::new();
    let got = decode_all(&mut dec, &stream[7..]);
    assert!(got[0].is_err());
    let ok: Vec<_> = got[1..].iter().cloned().map(Result::unwrap).collect();
    assert_eq!(ok, msgs[1..]);
}

#[test]
fn reset_drops_the_partial_frame() {
    let frame = wire(&HostMsg::StopStreaming);
    let mut dec = HostMsgDecoder::new();
    assert!(decode_all(&mut dec, &frame[..3]).is_empty());
    assert_eq!(dec.pending(), 3);
    dec.reset();
    assert_eq!(dec.pending(), 0);
    assert_eq!(
        decode_all(&mut dec, &frame),
        vec![Ok(HostMsg::StopStreaming)]
    );
    assert_eq!(dec.counters().bytes_discarded, 3);
    assert_counters_add_up(&dec);
}

#[test]
fn decoder_with_another_version_accepts_only_that_version() {
    let mut out = [0; 64];
    let n = encode_versioned(7, &HostMsg::RequestHello, &mut out).unwrap();
    let mut v7 = Decoder::<HostMsg, 32>::with_version(7);
    assert_eq!(
        decode_all(&mut v7, &out[..n]),
        vec![Ok(HostMsg::RequestHello)]
    );
    let mut v1 = HostMsgDecoder::new();
    assert_eq!(
        decode_all(&mut v1, &out[..n]),
        vec![Err(FrameError::UnknownVersion(7))]
    );
}

#[test]
fn long_generic_messages_survive_cobs_block_boundaries() {
    // The framing is generic: bodies past 254 bytes need several COBS blocks. Runs of
    // non-zero bytes of every length around the 254 boundary, placed at the end too.
    for run in [252usize, 253, 254, 255, 256, 507, 508, 509] {
        for tail_zero in [false, true] {
            let mut payload: heapless::Vec<u8, 600> =
                (0..run).map(|i| (i % 255 + 1) as u8).collect();
            if tail_zero {
                payload.push(0).unwrap();
            }
            let mut out = [0u8; max_wire_len(620)];
            let n = encode(&payload, &mut out).unwrap();
            let mut dec = Decoder::<heapless::Vec<u8, 600>, 700>::new();
            assert_eq!(
                decode_all(&mut dec, &out[..n]),
                vec![Ok(payload.clone())],
                "run {run}"
            );
            for len in 0..n {
                assert_eq!(
                    encode(&payload, &mut out[..len]),
                    Err(EncodeError::BufferTooSmall)
                );
            }
        }
    }
}

#[test]
fn min_body_is_version_tag_and_crc() {
    assert_eq!(MIN_BODY, 6);
    // The shortest real frame: a unit variant.
    assert_eq!(wire(&HostMsg::StartStreaming).len(), 1 + MIN_BODY + 1);
}

#[test]
fn hello_version_check_names_both_versions() {
    assert_eq!(hello().check_version(), Ok(()));
    let old = Hello {
        protocol_version: 0,
        ..hello()
    };
    let err = old.check_version().unwrap_err();
    assert_eq!(err, VersionMismatch { edge: 0 });
    assert_eq!(
        err.to_string(),
        "the edge speaks avp protocol v0, this build speaks v1; flash matching firmware"
    );
}

#[test]
fn dequantisers_follow_the_documented_formulas() {
    let d = dsp();
    assert_eq!(d.mel_db(0), -100.0);
    assert_eq!(d.mel_db(200), 0.0);
    assert_eq!(d.mel_db(255), 27.5);
    assert_eq!(d.strength(1234), 12.34);
    assert_eq!(d.strength_to_wire(12.34), 1234);
    assert_eq!(d.strength_to_wire(-3.0), 0);
    assert_eq!(d.strength_to_wire(1e9), u16::MAX);
    assert_eq!(d.onset_time_us(10_000_000), 10_016_000);
    let early = DspConfig {
        onset_offset_us: -50,
        ..dsp()
    };
    assert_eq!(early.onset_time_us(20), 0);
}

#[test]
fn pong_offset_and_rtt_are_ntp_style() {
    // Host sends at 1000; 40 µs to the edge whose clock is 5000 ahead; 10 µs turnaround;
    // 60 µs back. offset = ((6040-1000) + (6050-1110)) / 2 = 4990 (asymmetry error -10).
    let pong = Pong {
        id: 1,
        t_host_us: 1000,
        t_edge_rx_us: 6040,
        t_edge_tx_us: 6050,
    };
    assert_eq!(pong.offset_and_rtt(1110), (4990, 100));
    // Symmetric delays give the exact offset.
    let sym = Pong {
        id: 1,
        t_host_us: 1000,
        t_edge_rx_us: 6050,
        t_edge_tx_us: 6060,
    };
    assert_eq!(sym.offset_and_rtt(1110), (5000, 100));
    // Edge clock behind the host: negative offset.
    let behind = Pong {
        id: 1,
        t_host_us: 10_000,
        t_edge_rx_us: 50,
        t_edge_tx_us: 50,
    };
    assert_eq!(behind.offset_and_rtt(10_100), (-10_000, 100));
    // Garbage never panics.
    let junk = Pong {
        id: 0,
        t_host_us: u64::MAX,
        t_edge_rx_us: 0,
        t_edge_tx_us: u64::MAX,
    };
    let _ = junk.offset_and_rtt(0);
}

#[test]
fn short_buffers_fail_even_when_the_crc_ends_in_zero() {
    // A body ending in 0x00 makes the COBS encoder reserve one more code byte than it checks
    // for; `encode` must still refuse a buffer one byte short. Find such a message.
    let msg = (0u32..)
        .map(|id| HostMsg::Ping(Ping { id, t_host_us: 0 }))
        .find(|m| {
            let mut body = [0u8; 64];
            let n = postcard::to_slice(m, &mut body[1..]).unwrap().len();
            body[0] = PROTOCOL_VERSION;
            CRC32C.checksum(&body[..n + 1]) >> 24 == 0
        })
        .unwrap();
    let need = wire(&msg).len();
    for len in 0..need {
        assert_eq!(
            encode(&msg, &mut vec![0; len]),
            Err(EncodeError::BufferTooSmall),
            "{len}"
        );
    }
    let mut dec = HostMsgDecoder::new();
    assert_eq!(decode_all(&mut dec, &wire(&msg)), vec![Ok(msg)]);
}
