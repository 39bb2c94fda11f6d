//! The firmware core as a board drives it: hello, frames, heartbeats, host commands, and a
//! full output queue that drops frames without ever blocking audio.

use avp_edge::firmware::{dsp_config, stream_recording, BoardInfo, Firmware, TX_QUEUE_LEN};
use avp_edge::{FrontEnd, HOP_LEN, HOP_US};
use avp_protocol::edge_link::{
    Config, CostUnit, EdgeMsg, EdgeMsgDecoder, HostMsg, Ping, MAX_WIRE_FRAME,
};

const INFO: BoardInfo = BoardInfo {
    board: "test-board",
    cost_unit: CostUnit::Instructions,
};

/// A deterministic, non-trivial hop (a chirp with some noise).
fn hop(j: usize) -> [i16; HOP_LEN] {
    core::array::from_fn(|i| {
        let n = (j * HOP_LEN + i) as f32;
        let x = (n * 0.01 + n * n * 1e-7).sin() * 8000.0
            + ((n as u32).wrapping_mul(2_654_435_761) >> 20) as f32;
        x as i16
    })
}

fn drain(core: &mut Firmware) -> Vec<EdgeMsg> {
    let mut decoder = EdgeMsgDecoder::new();
    let mut out = Vec::new();
    while let Some(frame) = core.pop_tx() {
        decoder.feed(&frame, |m| {
            out.push(m.expect("the core only sends valid frames"))
        });
    }
    out
}

fn send(core: &mut Firmware, msg: &HostMsg, now_us: u64) {
    let mut buf = [0u8; MAX_WIRE_FRAME];
    let n = avp_protocol::encode(msg, &mut buf).unwrap();
    core.receive(&buf[..n], now_us);
}

fn frames(msgs: &[EdgeMsg]) -> Vec<&avp_protocol::edge_link::FeatureFrame> {
    msgs.iter()
        .filter_map(|m| {
            if let EdgeMsg::Frame(f) = m {
                Some(f)
            } else {
                None
            }
        })
        .collect()
}

#[test]
fn boots_with_a_hello_describing_the_front_end() {
    let mut core = Firmware::new(INFO);
    core.boot(5);
    let msgs = drain(&mut core);
    let [EdgeMsg::Hello(hello)] = msgs.as_slice() else {
        panic!("expected one hello, got {msgs:?}")
    };
    assert_eq!(hello.protocol_version, avp_protocol::PROTOCOL_VERSION);
    assert_eq!(hello.board.as_str(), "test-board");
    assert_eq!(hello.dsp, dsp_config());
    assert_eq!(
        (
            hello.dsp.sample_rate_hz,
            hello.dsp.hop_len,
            hello.dsp.n_mels
        ),
        (16_000, 160, 64)
    );
}

#[test]
fn frames_carry_the_front_end_output_and_their_first_sample_time() {
    let mut core = Firmware::new(INFO);
    let mut reference = FrontEnd::new();
    core.boot(0);
    drain(&mut core);
    let t0 = 1_000_000;
    let mut expected = Vec::new();
    for j in 0..20 {
        core.audio_hop(&hop(j), t0 + j as u64 * HOP_US);
        expected.extend(reference.push_hop(&hop(j)));
    }
    let msgs = drain(&mut core);
    let got = frames(&msgs);
    assert_eq!(got.len(), 17, "frame k completes with hop k + 3");
    for (k, (f, e)) in got.iter().zip(&expected).enumerate() {
        assert_eq!(f.seq, k as u32);
        assert_eq!(
            f.t_edge_us,
            t0 + k as u64 * HOP_US,
            "the time of frame k's first sample"
        );
        assert_eq!(f.mel, e.mel_q);
        assert_eq!((f.onset_strength, f.onset), (e.onset_strength_q, e.onset));
    }
}

#[test]
fn a_full_queue_drops_new_frames_and_counts_them() {
    let mut core = Firmware::new(INFO);
    core.boot(0);
    drain(&mut core);
    let hops = 3 + TX_QUEUE_LEN + 10;
    for j in 0..hops {
        core.audio_hop(&hop(j), j as u64 * HOP_US); // nobody drains: the link is stalled
    }
    assert_eq!(core.counters().frames_dropped, 10);
    let got = drain(&mut core);
    let seqs: Vec<u32> = frames(&got).iter().map(|f| f.seq).collect();
    assert_eq!(seqs, (0..TX_QUEUE_LEN as u32).collect::<Vec<_>>());
    core.audio_hop(&hop(hops), hops as u64 * HOP_US);
    let next = drain(&mut core);
    assert_eq!(
        frames(&next)[0].seq,
        TX_QUEUE_LEN as u32 + 10,
        "the host sees the gap"
    );
}

#[test]
fn ping_is_answered_ahead_of_queued_frames() {
    let mut core = Firmware::new(INFO);
    core.boot(0);
    for j in 0..8 {
        core.audio_hop(&hop(j), j as u64 * HOP_US);
    }
    send(
        &mut core,
        &HostMsg::Ping(Ping {
            id: 7,
            t_host_us: 123,
        }),
        90_000,
    );
    let msgs = drain(&mut core);
    let EdgeMsg::Pong(pong) = &msgs[0] else {
        panic!("pong first, got {:?}", msgs[0])
    };
    assert_eq!(
        (pong.id, pong.t_host_us, pong.t_edge_rx_us),
        (7, 123, 90_000)
    );
}

#[test]
fn configure_is_acknowledged_with_what_took_effect() {
    let mut core = Firmware::new(INFO);
    let wanted = Config {
        heartbeat_interval_ms: 250,
        onset_threshold: 512,
        onset_refractory_ms: 95,
    };
    send(&mut core, &HostMsg::Configure(wanted), 0);
    let msgs = drain(&mut core);
    let [EdgeMsg::ConfigAck(ack)] = msgs.as_slice() else {
        panic!("{msgs:?}")
    };
    assert_eq!(ack.heartbeat_interval_ms, 250);
    assert_eq!(ack.onset_threshold, 512, "2.0 dB is representable");
    assert_eq!(ack.onset_refractory_ms, 100, "rounded up to whole hops");
    core.boot(0);
    drain(&mut core);
    core.tick(250_000);
    assert!(
        matches!(drain(&mut core).as_slice(), [EdgeMsg::Heartbeat(_)]),
        "new heartbeat period"
    );
}

#[test]
fn stop_and_start_streaming_leave_no_gap() {
    let mut core = Firmware::new(INFO);
    core.boot(0);
    drain(&mut core);
    for j in 0..6 {
        core.audio_hop(&hop(j), j as u64 * HOP_US);
    }
    send(&mut core, &HostMsg::StopStreaming, 0);
    for j in 6..20 {
        core.audio_hop(&hop(j), j as u64 * HOP_US);
    }
    send(&mut core, &HostMsg::StartStreaming, 0);
    core.audio_hop(&hop(20), 20 * HOP_US);
    let seqs: Vec<u32> = frames(&drain(&mut core)).iter().map(|f| f.seq).collect();
    assert_eq!(seqs, vec![0, 1, 2, 3]);
}

#[test]
fn garbage_from_the_host_is_counted_and_harmless() {
    let mut core = Firmware::new(INFO);
    let junk: Vec<u8> = (0..2000u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    core.receive(&junk, 0);
    assert!(core.counters().host_rx_errors > 0);
    // Hosts lead each command with a delimiter (an empty frame, ignored) for this reason.
    core.receive(&[0], 0);
    send(&mut core, &HostMsg::RequestHello, 0);
    assert!(
        drain(&mut core)
            .iter()
            .any(|m| matches!(m, EdgeMsg::Hello(_))),
        "still answers after garbage"
    );
}

#[test]
fn heartbeats_report_counters_and_cost() {
    let mut core = Firmware::new(INFO);
    core.boot(0);
    drain(&mut core);
    core.audio_dropped(2);
    core.hop_cost(100);
    core.hop_cost(300);
    core.tick(1_000_000);
    let msgs = drain(&mut core);
    let [EdgeMsg::Heartbeat(hb)] = msgs.as_slice() else {
        panic!("{msgs:?}")
    };
    assert_eq!(
        (
            hb.audio_blocks_dropped,
            hb.cost_per_hop_mean,
            hb.cost_per_hop_max
        ),
        (2, 200, 300)
    );
    assert_eq!(hb.cost_unit, CostUnit::Instructions);
    core.tick(1_500_000);
    assert!(drain(&mut core).is_empty(), "next heartbeat not due yet");
}

#[test]
fn a_recording_streams_as_a_live_core_would() {
    let pcm: Vec<i16> = (0..30).flat_map(hop).collect();
    let mut wire = Vec::new();
    stream_recording(INFO, &pcm, |f| wire.extend_from_slice(f));
    let mut decoder = EdgeMsgDecoder::new();
    let mut seqs = Vec::new();
    decoder.feed(&wire, |m| {
        if let Ok(EdgeMsg::Frame(f)) = m {
            assert_eq!(
                f.t_edge_us,
                u64::from(f.seq) * HOP_US,
                "sample clock from 0"
            );
            seqs.push(f.seq);
        }
    });
    assert_eq!(seqs, (0..27).collect::<Vec<_>>());
    assert_eq!(decoder.counters().errors(), 0);
}
