//! Messages and strategies shared by the integration tests.
#![allow(dead_code)] // each test binary uses a different subset

use avp_protocol::edge_link::*;
use avp_protocol::N_MELS;
use heapless::String;
use proptest::prelude::*;

/// The front end of the root ARCHITECTURE.md ("Contracts"), with a plausible quantisation.
pub fn dsp() -> DspConfig {
    DspConfig {
        sample_rate_hz: 16_000,
        frame_len: 512,
        hop_len: 160,
        n_mels: 64,
        fmin_hz: 0.0,
        fmax_hz: 8000.0,
        mel_floor_db: -100.0,
        mel_step_db: 0.5,
        onset_strength_scale: 100.0,
        onset_offset_us: 16_000,
    }
}

/// The FeatureFrame that `protocol/README.md` shows on the wire: frame 1000, 10 s after boot.
pub fn readme_frame() -> FeatureFrame {
    let mut mel = [0u8; N_MELS];
    for (i, m) in mel.iter_mut().enumerate().take(56) {
        *m = 200 - 3 * i as u8;
    }
    FeatureFrame {
        seq: 1000,
        t_edge_us: 10_000_000,
        mel,
        onset_strength: 1234,
        onset: true,
    }
}

pub fn hello() -> Hello {
    Hello {
        protocol_version: avp_protocol::PROTOCOL_VERSION,
        firmware_version: String::try_from("0.1.0").unwrap(),
        board: String::try_from("mps2-an386").unwrap(),
        dsp: dsp(),
    }
}

/// One of each EdgeMsg variant.
pub fn edge_samples() -> [EdgeMsg; 5] {
    [
        EdgeMsg::Hello(hello()),
        EdgeMsg::Frame(readme_frame()),
        EdgeMsg::Heartbeat(Heartbeat {
            t_edge_us: 1_000_000,
            frames_sent: 100,
            frames_dropped: 1,
            audio_blocks_dropped: 0,
            host_rx_errors: 2,
            cost_per_hop_mean: 120_000,
            cost_per_hop_max: 150_000,
            cost_unit: CostUnit::Cycles,
        }),
        EdgeMsg::Pong(Pong {
            id: 7,
            t_host_us: 5,
            t_edge_rx_us: 1000,
            t_edge_tx_us: 1010,
        }),
        EdgeMsg::ConfigAck(config()),
    ]
}

pub fn config() -> Config {
    Config {
        heartbeat_interval_ms: 1000,
        onset_threshold: 150,
        onset_refractory_ms: 50,
    }
}

/// One of each HostMsg variant.
pub fn host_samples() -> [HostMsg; 5] {
    [
        HostMsg::Ping(Ping {
            id: 7,
            t_host_us: 5,
        }),
        HostMsg::Configure(config()),
        HostMsg::StartStreaming,
        HostMsg::StopStreaming,
        HostMsg::RequestHello,
    ]
}

/// Encodes into a fresh Vec (tests only; the crate itself never allocates).
pub fn wire<M: serde::Serialize>(msg: &M) -> Vec<u8> {
    let mut out = vec![0u8; 4096];
    let n = avp_protocol::encode(msg, &mut out).expect("fits");
    out.truncate(n);
    out
}

// ---- proptest strategies ----

fn hstring<const N: usize>() -> impl Strategy<Value = String<N>> {
    // Any Unicode, cut to whole characters within the capacity (bytes, not chars).
    any::<std::string::String>().prop_map(|s| {
        let mut out = String::new();
        for c in s.chars() {
            if out.push(c).is_err() {
                break;
            }
        }
        out
    })
}

/// Finite floats: NaN would make `PartialEq` round-trip checks meaningless.
fn finite() -> impl Strategy<Value = f32> {
    prop::num::f32::NORMAL | prop::num::f32::SUBNORMAL | prop::num::f32::ZERO
}

pub fn dsp_strategy() -> impl Strategy<Value = DspConfig> {
    (
        any::<(u32, u16, u16, u8)>(),
        [finite(), finite(), finite(), finite(), finite()],
        any::<i32>(),
    )
        .prop_map(|((sr, fl, hl, nm), f, off)| DspConfig {
            sample_rate_hz: sr,
            frame_len: fl,
            hop_len: hl,
            n_mels: nm,
            fmin_hz: f[0],
            fmax_hz: f[1],
            mel_floor_db: f[2],
            mel_step_db: f[3],
            onset_strength_scale: f[4],
            onset_offset_us: off,
        })
}

pub fn frame_strategy() -> impl Strategy<Value = FeatureFrame> {
    (
        any::<u32>(),
        any::<u64>(),
        any::<[u8; N_MELS]>(),
        any::<u16>(),
        any::<bool>(),
    )
        .prop_map(
            |(seq, t_edge_us, mel, onset_strength, onset)| FeatureFrame {
                seq,
                t_edge_us,
                mel,
                onset_strength,
                onset,
            },
        )
}

pub fn config_strategy() -> impl Strategy<Value = Config> {
    any::<(u16, u16, u16)>().prop_map(|(h, t, r)| Config {
        heartbeat_interval_ms: h,
        onset_threshold: t,
        onset_refractory_ms: r,
    })
}

pub fn edge_strategy() -> impl Strategy<Value = EdgeMsg> {
    prop_oneof![
        (
            any::<u8>(),
            hstring::<16>(),
            hstring::<24>(),
            dsp_strategy()
        )
            .prop_map(
                |(protocol_version, firmware_version, board, dsp)| EdgeMsg::Hello(Hello {
                    protocol_version,
                    firmware_version,
                    board,
                    dsp
                })
            ),
        frame_strategy().prop_map(EdgeMsg::Frame),
        (any::<(u64, u32, u32, u32, u32, u32, u32)>(), any::<bool>()).prop_map(|(h, instr)| {
            EdgeMsg::Heartbeat(Heartbeat {
                t_edge_us: h.0,
                frames_sent: h.1,
                frames_dropped: h.2,
                audio_blocks_dropped: h.3,
                host_rx_errors: h.4,
                cost_per_hop_mean: h.5,
                cost_per_hop_max: h.6,
                cost_unit: if instr {
                    CostUnit::Instructions
                } else {
                    CostUnit::Cycles
                },
            })
        }),
        any::<(u32, u64, u64, u64)>().prop_map(|(id, a, b, c)| EdgeMsg::Pong(Pong {
            id,
            t_host_us: a,
            t_edge_rx_us: b,
            t_edge_tx_us: c
        })),
        config_strategy().prop_map(EdgeMsg::ConfigAck),
    ]
}

pub fn host_strategy() -> impl Strategy<Value = HostMsg> {
    prop_oneof![
        any::<(u32, u64)>().prop_map(|(id, t_host_us)| HostMsg::Ping(Ping { id, t_host_us })),
        config_strategy().prop_map(HostMsg::Configure),
        Just(HostMsg::StartStreaming),
        Just(HostMsg::StopStreaming),
        Just(HostMsg::RequestHello),
    ]
}
