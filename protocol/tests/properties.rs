//! Property tests: round trips, and the decoder's behaviour on hostile byte streams.
mod common;

use avp_protocol::edge_link::*;
use avp_protocol::*;
use common::*;
use proptest::prelude::*;

fn decode_all<M: serde::de::DeserializeOwned, const N: usize>(
    dec: &mut Decoder<M, N>,
    bytes: &[u8],
) -> Vec<Result<M, FrameError>> {
    let mut got = Vec::new();
    dec.feed(bytes, |r| got.push(r));
    got
}

fn counters_add_up<M: serde::de::DeserializeOwned, const N: usize>(dec: &Decoder<M, N>) -> bool {
    let c = dec.counters();
    c.bytes_received == c.bytes_accepted + c.bytes_discarded + c.delimiters() + dec.pending() as u64
}

proptest! {
    #[test]
    fn every_edge_message_round_trips(msg in edge_strategy()) {
        let bytes = wire(&msg);
        prop_assert!(bytes.len() <= EDGE_MSG_MAX_WIRE);
        let mut dec = EdgeMsgDecoder::new();
        prop_assert_eq!(decode_all(&mut dec, &bytes), vec![Ok(msg)]);
    }

    #[test]
    fn every_host_message_round_trips(msg in host_strategy()) {
        let bytes = wire(&msg);
        prop_assert!(bytes.len() <= HOST_MSG_MAX_WIRE);
        let mut dec = HostMsgDecoder::new();
        prop_assert_eq!(decode_all(&mut dec, &bytes), vec![Ok(msg)]);
    }

    #[test]
    fn arbitrary_bytes_never_panic_and_yield_no_message(
        bytes in prop::collection::vec(any::<u8>(), 0..2000),
    ) {
        let mut edge = EdgeMsgDecoder::new();
        let mut host = HostMsgDecoder::new();
        let got_edge = decode_all(&mut edge, &bytes);
        let got_host = decode_all(&mut host, &bytes);
        // A random frame passes the CRC with probability 2^-32.
        prop_assert!(got_edge.iter().all(Result::is_err));
        prop_assert!(got_host.iter().all(Result::is_err));
        prop_assert_eq!(edge.counters().errors(), got_edge.len() as u64);
        prop_assert_eq!(edge.counters().bytes_received, bytes.len() as u64);
        let zeros = bytes.iter().filter(|&&b| b == 0).count() as u64;
        prop_assert_eq!(edge.counters().delimiters(), zeros);
        prop_assert!(counters_add_up(&edge));
        prop_assert!(counters_add_up(&host));
    }

    #[test]
    fn frames_among_garbage_arrive_in_order_and_only_as_sent(
        parts in prop::collection::vec(
            (prop::collection::vec(any::<u8>(), 0..40), frame_strategy()),
            1..30,
        ),
    ) {
        // Unique seqs identify each sent frame.
        let sent: Vec<FeatureFrame> = parts
            .iter()
            .enumerate()
            .map(|(i, (_, f))| FeatureFrame { seq: i as u32, ..f.clone() })
            .collect();
        let mut stream = Vec::new();
        let mut must_arrive = Vec::new();
        for ((garbage, _), frame) in parts.iter().zip(&sent) {
            stream.extend(garbage);
            // A frame right after a delimiter (or the stream start) cannot be damaged.
            if stream.last().is_none_or(|&b| b == 0) {
                must_arrive.push(frame.seq);
            }
            stream.extend(wire(&EdgeMsg::Frame(frame.clone())));
        }
        let mut dec = EdgeMsgDecoder::new();
        let got: Vec<FeatureFrame> = decode_all(&mut dec, &stream)
            .into_iter()
            .filter_map(|r| match r {
                Ok(EdgeMsg::Frame(f)) => Some(f),
                Ok(other) => panic!("never sent: {other:?}"),
                Err(_) => None,
            })
            .collect();
        for pair in got.windows(2) {
            prop_assert!(pair[0].seq < pair[1].seq, "out of order or duplicated");
        }
        for f in &got {
            prop_assert_eq!(f, &sent[f.seq as usize]);
        }
        let got_seqs: Vec<u32> = got.iter().map(|f| f.seq).collect();
        for seq in must_arrive {
            prop_assert!(got_seqs.contains(&seq), "clean frame {} lost", seq);
        }
        prop_assert!(counters_add_up(&dec));
    }

    #[test]
    fn bit_flips_are_caught_and_the_next_frame_survives(
        msg in edge_strategy(),
        flips in prop::collection::vec((any::<prop::sample::Index>(), 0u8..8), 1..4),
    ) {
        let mut bytes = wire(&msg);
        let original = bytes.clone();
        for (at, bit) in &flips {
            let i = at.index(bytes.len());
            bytes[i] ^= 1 << bit;
        }
        prop_assume!(bytes != original); // two flips of the same bit cancel
        // Close the damaged frame even if the delimiter was hit, then send a good one.
        bytes.push(0);
        let good = EdgeMsg::ConfigAck(config());
        bytes.extend(wire(&good));
        let mut dec = EdgeMsgDecoder::new();
        let mut got = decode_all(&mut dec, &bytes);
        prop_assert_eq!(got.pop(), Some(Ok(good)));
        prop_assert!(got.iter().all(Result::is_err), "corruption slipped through: {:?}", got);
    }

    #[test]
    fn truncated_frames_are_rejected(msg in edge_strategy(), cut in any::<prop::sample::Index>()) {
        let full = wire(&msg);
        let keep = cut.index(full.len() - 1); // drop at least the delimiter
        let mut bytes = full[..keep].to_vec();
        bytes.push(0);
        bytes.extend(&full);
        let mut dec = EdgeMsgDecoder::new();
        let got = decode_all(&mut dec, &bytes);
        let expect_first_error = usize::from(keep > 0);
        prop_assert_eq!(got.len(), 1 + expect_first_error);
        if keep > 0 {
            prop_assert!(matches!(
                got[0],
                Err(FrameError::Cobs | FrameError::Truncated | FrameError::BadCrc)
            ));
        }
        prop_assert_eq!(got.last(), Some(&Ok(msg)));
    }

    #[test]
    fn oversize_runs_are_dropped_whole(
        junk in prop::collection::vec(1u8..=255, HOST_MSG_MAX_WIRE..500),
        msg in host_strategy(),
    ) {
        let mut bytes = junk.clone();
        bytes.push(0);
        bytes.extend(wire(&msg));
        let mut dec = HostMsgDecoder::new();
        prop_assert_eq!(decode_all(&mut dec, &bytes), vec![Err(FrameError::Oversize), Ok(msg)]);
        prop_assert_eq!(dec.counters().bytes_discarded, junk.len() as u64);
        prop_assert!(counters_add_up(&dec));
    }

    #[test]
    fn unknown_versions_are_named_and_dropped(version in any::<u8>(), msg in host_strategy()) {
        prop_assume!(version != PROTOCOL_VERSION);
        let mut out = [0u8; MAX_WIRE_FRAME];
        let n = encode_versioned(version, &msg, &mut out).unwrap();
        let mut dec = HostMsgDecoder::new();
        prop_assert_eq!(decode_all(&mut dec, &out[..n]), vec![Err(FrameError::UnknownVersion(version))]);
        prop_assert_eq!(dec.counters().unknown_version, 1);
    }

    #[test]
    fn resync_at_the_first_good_frame_after_garbage(
        garbage in prop::collection::vec(any::<u8>(), 0..300),
        msgs in prop::collection::vec(edge_strategy(), 1..6),
    ) {
        let mut bytes = garbage;
        bytes.push(0);
        let before = {
            let mut probe = EdgeMsgDecoder::new();
            decode_all(&mut probe, &bytes)
        };
        for m in &msgs {
            bytes.extend(wire(m));
        }
        let mut dec = EdgeMsgDecoder::new();
        let got = decode_all(&mut dec, &bytes);
        let (head, tail) = got.split_at(before.len());
        prop_assert!(head.iter().all(Result::is_err));
        let tail: Vec<EdgeMsg> = tail.iter().cloned().map(Result::unwrap).collect();
        prop_assert_eq!(tail, msgs);
    }

    #[test]
    fn long_generic_payloads_round_trip(payload in prop::collection::vec(any::<u8>(), 0..1000)) {
        let payload: heapless::Vec<u8, 1000> = payload.into_iter().collect();
        let mut out = [0u8; avp_protocol::framing::max_wire_len(1002)];
        let n = encode(&payload, &mut out).unwrap();
        prop_assert!(!out[..n - 1].contains(&0));
        let mut dec = Decoder::<heapless::Vec<u8, 1000>, 1100>::new();
        prop_assert_eq!(decode_all(&mut dec, &out[..n]), vec![Ok(payload)]);
    }

    #[test]
    fn seq_tracker_counts_exactly_the_gaps(steps in prop::collection::vec(1u32..50, 1..200), start in 1u32..1000) {
        let mut t = SeqTracker::new();
        let mut seq = start;
        t.observe(seq);
        let mut lost = 0u64;
        for step in &steps {
            seq += step;
            lost += u64::from(step - 1);
            let event = t.observe(seq);
            let expected = if *step == 1 { SeqEvent::InOrder } else { SeqEvent::Gap { lost: step - 1 } };
            prop_assert_eq!(event, expected);
        }
        prop_assert_eq!(t.counters().lost, lost);
        prop_assert_eq!(t.counters().received, steps.len() as u64 + 1);
        prop_assert_eq!(t.counters().restarts + t.counters().late, 0);
    }
}
