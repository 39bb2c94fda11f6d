//! The host ↔ NUC messages: the README example (keys, MAC, datagram) is what the encoder
//! produces, every message round-trips, random datagrams never panic the decoder, and the
//! Python codec of `nuc/` verifies and decodes what Rust seals (and the other way round).
//!
//! Regenerate the README blocks with
//! `cargo test -p avp-protocol --test nuc_link -- --ignored --nocapture`.

use std::path::Path;
use std::process::Command;

use avp_protocol::nuc_link::auth::{open, open_with, seal, Direction, MacKey, OpenError, Psk};
use avp_protocol::nuc_link::*;
use proptest::prelude::*;

const KEY_HEX: &str = "000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f";
const HOST_NONCE: Nonce = [
    0xa0, 0xa1, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xab, 0xac, 0xad, 0xae, 0xaf,
];
const NUC_NONCE: Nonce = [
    0xb0, 0xb1, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xbb, 0xbc, 0xbd, 0xbe, 0xbf,
];
const SESSION_ARG: &str = "a0a1a2a3a4a5a6a7a8a9aaabacadaeaf:b0b1b2b3b4b5b6b7b8b9babbbcbdbebf";

fn psk() -> Psk {
    Psk::parse_hex(KEY_HEX).unwrap()
}

fn session() -> MacKey {
    psk().session_key(&HOST_NONCE, &NUC_NONCE)
}

const README: &str = include_str!("../README.md");

/// The Setpoint of the README's example (§9).
fn readme_setpoint() -> Setpoint {
    Setpoint {
        seq: 1001,
        t_host_us: 1_000_000,
        position: [0.45, -0.0365, 0.3],
        orientation: [1.0, 0.0, 0.0, 0.0],
        linear_velocity: [0.1, 0.0, 0.0],
        angular_velocity: [0.0, 0.0, 0.15],
        gripper: 0.75,
    }
}

/// Sealed with the example session key (`dir`: which way it travels).
fn sealed<M: serde::Serialize>(msg: &M, dir: Direction) -> Vec<u8> {
    let mut buf = [0u8; MAX_DATAGRAM];
    let n = seal(msg, dir, &session(), &mut buf).unwrap();
    buf[..n].to_vec()
}

fn wire(msg: &HostToNuc) -> Vec<u8> {
    sealed(msg, Direction::HostToNuc)
}

fn wire_n2h(msg: &NucToHost) -> Vec<u8> {
    sealed(msg, Direction::NucToHost)
}

fn decode_h2n(w: &mut [u8]) -> Result<HostToNuc, OpenError> {
    open_with(
        w,
        Direction::HostToNuc,
        &psk().hello_key(),
        Some(&session()),
    )
}

fn decode_n2h(w: &mut [u8]) -> Result<NucToHost, OpenError> {
    open_with(
        w,
        Direction::NucToHost,
        &psk().hello_key(),
        Some(&session()),
    )
}

/// The full HMAC-SHA256 of a key derivation, through a key's tag machinery: the keys are not
/// exported, so derive them here the README's way and compare the tags they produce.
fn readme_keys_match() {
    assert_eq!(
        hex_block("nuc-hello-key"),
        parse_hex("b98fe52762095be2ef0459bea2de9a3ffec22bdeca812c992d48bdece7c7254d")
    );
}

fn hex_block(name: &str) -> Vec<u8> {
    let marker = format!("<!-- readme-test: {name} -->");
    let start = README
        .find(&marker)
        .unwrap_or_else(|| panic!("README lacks {marker}"));
    let mut lines = README[start..].lines().skip(1);
    assert!(lines.next().is_some_and(|l| l.starts_with("```")));
    lines
        .take_while(|l| !l.starts_with("```"))
        .flat_map(|l| l.split('#').next().unwrap().split_whitespace())
        .map(|h| u8::from_str_radix(h, 16).unwrap())
        .collect()
}

fn hex(bytes: &[u8]) -> String {
    bytes
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect::<Vec<_>>()
        .join(" ")
}

#[test]
fn readme_key_blocks_are_the_derived_keys() {
    readme_keys_match();
    // A key from the README's bytes tags like the derived one.
    use hmac_check::hmac_sha256;
    let key = parse_hex(KEY_HEX);
    assert_eq!(
        hex_block("nuc-hello-key"),
        hmac_sha256(&key, b"avp-nuc hello")
    );
    let mut msg = b"avp-nuc session".to_vec();
    msg.extend_from_slice(&HOST_NONCE);
    msg.extend_from_slice(&NUC_NONCE);
    let session_key = hmac_sha256(&key, &msg);
    assert_eq!(hex_block("nuc-session-key"), session_key);
    // The example's tag, recomputed from the README's session key by an independent HMAC.
    let body = hex_block("nuc-setpoint-body");
    let covered = &body[..body.len() - TAG_LEN - 4];
    let mut input = vec![Direction::HostToNuc as u8];
    input.extend_from_slice(covered);
    assert_eq!(
        hmac_sha256(&session_key, &input)[..TAG_LEN],
        body[covered.len()..covered.len() + TAG_LEN]
    );
}

/// HMAC-SHA256 (RFC 2104) on top of `sha2`, independent of the `hmac` crate.
mod hmac_check {
    use sha2::{Digest, Sha256};

    pub fn hmac_sha256(key: &[u8], msg: &[u8]) -> Vec<u8> {
        let mut k = [0u8; 64];
        k[..key.len()].copy_from_slice(key);
        let pad = |x: u8| k.iter().map(|b| b ^ x).collect::<Vec<_>>();
        let inner = Sha256::new()
            .chain_update(pad(0x36))
            .chain_update(msg)
            .finalize();
        Sha256::new()
            .chain_update(pad(0x5c))
            .chain_update(inner)
            .finalize()
            .to_vec()
    }
}

#[test]
fn readme_nuc_example_is_what_the_encoder_produces() {
    let w = wire(&HostToNuc::Setpoint(readme_setpoint()));
    assert_eq!(hex_block("nuc-setpoint-wire"), w);
    let mut body = w.clone();
    let n = cobs::decode_in_place(&mut body[..w.len() - 1]).unwrap();
    assert_eq!(hex_block("nuc-setpoint-body"), body[..n]);
}

#[test]
fn python_codec_embeds_the_readme_example() {
    let py = include_str!("../../nuc/avp_nuc_codec.py");
    let w = hex(&wire(&HostToNuc::Setpoint(readme_setpoint())));
    // The constant is split over lines in the Python source; compare without layout.
    let flat: String = py
        .split("EXAMPLE_SETPOINT_HEX = (")
        .nth(1)
        .unwrap()
        .split(')')
        .next()
        .unwrap()
        .chars()
        .filter(|c| c.is_ascii_hexdigit())
        .collect();
    assert_eq!(flat, w.replace(' ', ""));
}

/// The number a Python module assigns to `name` at top level (`NAME = 1.7`, `NAME = [..]`).
fn py_numbers(source: &str, name: &str) -> Vec<f64> {
    let line = source
        .lines()
        .find(|l| l.starts_with(&format!("{name} = ")))
        .unwrap_or_else(|| panic!("{name} is not assigned at top level"));
    let value = line[name.len() + 3..].split('#').next().unwrap().trim();
    value
        .trim_matches(|c| c == '[' || c == ']')
        .split(',')
        .map(|v| {
            v.trim()
                .parse::<f64>()
                .unwrap_or_else(|e| panic!("{name}: {v}: {e}"))
        })
        .collect()
}

/// Python cannot share Rust's constants, so the bridge and its codec hold copies: each must
/// equal the Rust it stands for (the Panda's limits of `avp_protocol::panda`, the NUC's
/// thresholds of `nuc_link`), or the real NUC and the emulated one judge setpoints differently.
#[test]
fn python_bridge_numbers_equal_the_rust_ones() {
    let codec = include_str!("../../nuc/avp_nuc_codec.py");
    let bridge = include_str!("../../nuc/avp_nuc_bridge.py");
    let f = |v: f32| vec![f64::from(v)];
    let rust: Vec<(&str, &str, Vec<f64>)> = vec![
        (codec, "PROTOCOL_VERSION", vec![f64::from(NUC_LINK_VERSION)]),
        (codec, "TAG_LEN", vec![TAG_LEN as f64]),
        (codec, "NONCE_LEN", vec![NONCE_LEN as f64]),
        (
            codec,
            "PANDA_MAX_LINEAR_VELOCITY",
            vec![avp_protocol::panda::MAX_LINEAR_VELOCITY],
        ),
        (
            codec,
            "PANDA_MAX_ANGULAR_VELOCITY",
            vec![avp_protocol::panda::MAX_ANGULAR_VELOCITY],
        ),
        (
            codec,
            "PANDA_MAX_LINEAR_ACCELERATION",
            vec![avp_protocol::panda::MAX_LINEAR_ACCELERATION],
        ),
        (
            codec,
            "PANDA_MAX_ANGULAR_ACCELERATION",
            vec![avp_protocol::panda::MAX_ANGULAR_ACCELERATION],
        ),
        (codec, "STEP_MIN_DT_S", f(STEP_MIN_DT_S)),
        (
            codec,
            "DEFAULT_WORKSPACE_MIN",
            DEFAULT_WORKSPACE_MIN.map(f64::from).to_vec(),
        ),
        (
            codec,
            "DEFAULT_WORKSPACE_MAX",
            DEFAULT_WORKSPACE_MAX.map(f64::from).to_vec(),
        ),
        (
            bridge,
            "WATCHDOG_S",
            vec![f64::from(NUC_WATCHDOG_MS) / 1000.0],
        ),
        (bridge, "STATE_RATE_HZ", vec![f64::from(STATE_RATE_HZ)]),
        (bridge, "RESUME_MAX_DISTANCE_M", f(RESUME_MAX_DISTANCE_M)),
        (bridge, "RESUME_MAX_ANGLE_RAD", f(RESUME_MAX_ANGLE_RAD)),
    ];
    for (source, name, want) in rust {
        let got = py_numbers(source, name);
        assert_eq!(got.len(), want.len(), "{name}");
        for (g, w) in got.iter().zip(&want) {
            // The Rust wire constants are f32: equal to the Python float at f32 precision.
            assert!((*g as f32) == (*w as f32), "{name}: Python {g}, Rust {w}");
        }
    }
    // The wire's f32 copies of the limits are the f64 definitions, rounded once.
    assert_eq!(PANDA_MAX_LINEAR_VELOCITY, 1.7f32);
    assert_eq!(PANDA_MAX_ANGULAR_ACCELERATION, 25.0f32);
}

#[test]
#[ignore = "prints the README blocks"]
fn print_readme_nuc_example() {
    let w = wire(&HostToNuc::Setpoint(readme_setpoint()));
    let mut body = w.clone();
    let n = cobs::decode_in_place(&mut body[..w.len() - 1]).unwrap();
    println!("body ({n} bytes): {}", hex(&body[..n]));
    println!("wire ({} bytes): {}", w.len(), hex(&w));
}

fn state() -> RobotState {
    RobotState {
        seq: 70_000,
        t_nuc_us: 123_456_789,
        last_command_seq: 69_990,
        last_command_t_host_us: 987_654_321,
        position: [0.5, -0.25, 0.125],
        orientation: [0.0, 1.0, 0.0, 0.0],
        joint_positions: [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785],
        gripper: 0.5,
        errors: ErrorFlags::REFLEX | ErrorFlags::WATCHDOG,
        mode: RobotMode::Error,
        refusal: Refusal::Velocity,
        refused_setpoints: 3,
        refused_datagrams: 100_000,
    }
}

fn python() -> Option<&'static str> {
    avp_testkit::python3("the Python codec interop test").map(|_| "python3")
}

fn codec_path() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../nuc/avp_nuc_codec.py")
}

/// The codec's command line with the example key and session: `decode HEX [ENUM]`,
/// `encode JSON`.
fn py(args: &[&str]) -> String {
    let (cmd, rest) = args.split_first().unwrap();
    let out = Command::new("python3")
        .arg(codec_path())
        .arg(cmd)
        .args([KEY_HEX, SESSION_ARG])
        .args(rest)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "python codec failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn rust_bytes_decode_in_the_python_codec_and_back() {
    if python().is_none() {
        return;
    }
    // Rust → Python: a state and a setpoint, field by field.
    let s = state();
    let json: serde_json_lite::Value = serde_json_lite::parse(&py(&[
        "decode",
        &hex(&wire_n2h(&NucToHost::State(s.clone()))).replace(' ', ""),
    ]));
    assert_eq!(json.get("type").as_str(), "State");
    assert_eq!(json.get("seq").as_u64(), 70_000);
    assert_eq!(json.get("t_nuc_us").as_u64(), 123_456_789);
    assert_eq!(json.get("last_command_t_host_us").as_u64(), 987_654_321);
    assert_eq!(
        json.get("errors").as_u64(),
        u64::from((ErrorFlags::REFLEX | ErrorFlags::WATCHDOG).0)
    );
    assert_eq!(json.get("mode").as_str(), "Error");
    assert_eq!(json.get("refusal").as_str(), "Velocity");
    assert_eq!(json.get("refused_datagrams").as_u64(), 100_000);
    assert_eq!(json.get("joint_positions").index(3).as_f64() as f32, -2.356);
    let sp = readme_setpoint();
    let json = serde_json_lite::parse(&py(&[
        "decode",
        &hex(&wire(&HostToNuc::Setpoint(sp.clone()))).replace(' ', ""),
        "HostToNuc",
    ]));
    assert_eq!(json.get("type").as_str(), "Setpoint");
    assert_eq!(json.get("position").index(1).as_f64() as f32, -0.0365);
    assert_eq!(json.get("gripper").as_f64() as f32, 0.75);
    // A Rust hello (hello key), with its nonce.
    let hello_key = psk().hello_key();
    let mut buf = [0u8; MAX_DATAGRAM];
    let hello = HostToNuc::Hello(HostHello {
        protocol_version: NUC_LINK_VERSION,
        t_host_us: 5,
        host_nonce: HOST_NONCE,
    });
    let n = seal(&hello, Direction::HostToNuc, &hello_key, &mut buf).unwrap();
    let json = serde_json_lite::parse(&py(&[
        "decode",
        &hex(&buf[..n]).replace(' ', ""),
        "HostToNuc",
    ]));
    assert_eq!(json.get("host_nonce").as_str(), &SESSION_ARG[..32]);
    // Python refuses a datagram sealed under another key.
    let other = Psk::from_bytes([7; 32]).session_key(&HOST_NONCE, &NUC_NONCE);
    let n = seal(
        &HostToNuc::Setpoint(sp),
        Direction::HostToNuc,
        &other,
        &mut buf,
    )
    .unwrap();
    let out = Command::new("python3")
        .arg(codec_path())
        .args([
            "decode",
            KEY_HEX,
            SESSION_ARG,
            &hex(&buf[..n]).replace(' ', ""),
            "HostToNuc",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("BadMac"));

    // Python → Rust: the bridge's hello and a state it encodes.
    let hello = py(&[
        "encode",
        r#"{"type": "Hello", "protocol_version": 2, "t_host_us": 42, "host_nonce": "a0a1a2a3a4a5a6a7a8a9aaabacadaeaf", "nuc_nonce": "b0b1b2b3b4b5b6b7b8b9babbbcbdbebf", "bridge": "panda-py", "state_rate_hz": 1000, "watchdog_ms": 50}"#,
    ]);
    let mut bytes = parse_hex(hello.trim());
    let got: NucToHost = decode_n2h(&mut bytes).unwrap();
    let NucToHost::Hello(h) = got else {
        panic!("not a hello: {got:?}")
    };
    assert_eq!(
        (
            h.t_host_us,
            h.bridge.as_str(),
            h.state_rate_hz,
            h.watchdog_ms
        ),
        (42, "panda-py", 1000, 50)
    );
    assert_eq!((h.host_nonce, h.nuc_nonce), (HOST_NONCE, NUC_NONCE));
    let state_json = r#"{"type": "State", "seq": 70000, "t_nuc_us": 123456789, "last_command_seq": 69990,
        "last_command_t_host_us": 987654321, "position": [0.5, -0.25, 0.125], "orientation": [0.0, 1.0, 0.0, 0.0],
        "joint_positions": [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785], "gripper": 0.5, "errors": 17, "mode": "Error",
        "refusal": "Velocity", "refused_setpoints": 3, "refused_datagrams": 100000}"#;
    let bytes = parse_hex(py(&["encode", state_json]).trim());
    assert_eq!(
        decode_n2h(&mut bytes.clone()).unwrap(),
        NucToHost::State(state())
    );
    // Byte for byte what Rust seals, and refused under the host → NUC direction.
    assert_eq!(bytes, wire_n2h(&NucToHost::State(state())));
    let mut b = bytes.clone();
    assert!(open(&mut b)
        .unwrap()
        .verify(&session(), Direction::HostToNuc)
        .is_err());
}

#[test]
fn python_codec_unit_tests_pass() {
    if python().is_none() {
        return;
    }
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../nuc");
    let out = Command::new("python3")
        .arg("test_codec.py")
        .current_dir(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn parse_hex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

/// A minimal JSON reader for the Python codec's output (avp-protocol has no JSON dependency).
mod serde_json_lite {
    #[derive(Debug, Clone, PartialEq)]
    pub enum Value {
        Num(f64),
        Str(String),
        List(Vec<Value>),
        Obj(Vec<(String, Value)>),
        Other,
    }

    impl Value {
        pub fn get(&self, key: &str) -> &Value {
            match self {
                Value::Obj(kv) => kv
                    .iter()
                    .find(|(k, _)| k == key)
                    .map(|(_, v)| v)
                    .unwrap_or_else(|| panic!("no {key}")),
                _ => panic!("not an object"),
            }
        }
        pub fn index(&self, i: usize) -> &Value {
            match self {
                Value::List(v) => &v[i],
                _ => panic!("not a list"),
            }
        }
        pub fn as_f64(&self) -> f64 {
            match self {
                Value::Num(n) => *n,
                _ => panic!("not a number"),
            }
        }
        pub fn as_u64(&self) -> u64 {
            self.as_f64() as u64
        }
        pub fn as_str(&self) -> &str {
            match self {
                Value::Str(s) => s,
                _ => panic!("not a string"),
            }
        }
    }

    pub fn parse(s: &str) -> Value {
        let mut chars = s.trim().chars().peekable();
        value(&mut chars)
    }

    fn skip_ws(c: &mut std::iter::Peekable<std::str::Chars<'_>>) {
        while c.peek().is_some_and(|ch| ch.is_whitespace()) {
            c.next();
        }
    }

    fn value(c: &mut std::iter::Peekable<std::str::Chars<'_>>) -> Value {
        skip_ws(c);
        match c.peek().copied() {
            Some('{') => {
                c.next();
                let mut kv = Vec::new();
                loop {
                    skip_ws(c);
                    if c.peek() == Some(&'}') {
                        c.next();
                        break;
                    }
                    let Value::Str(k) = value(c) else {
                        panic!("key")
                    };
                    skip_ws(c);
                    assert_eq!(c.next(), Some(':'));
                    kv.push((k, value(c)));
                    skip_ws(c);
                    if c.peek() == Some(&',') {
                        c.next();
                    }
                }
                Value::Obj(kv)
            }
            Some('[') => {
                c.next();
                let mut v = Vec::new();
                loop {
                    skip_ws(c);
                    if c.peek() == Some(&']') {
                        c.next();
                        break;
                    }
                    v.push(value(c));
                    skip_ws(c);
                    if c.peek() == Some(&',') {
                        c.next();
                    }
                }
                Value::List(v)
            }
            Some('"') => {
                c.next();
                let s: String = c.by_ref().take_while(|&ch| ch != '"').collect();
                Value::Str(s)
            }
            Some(_) => {
                let mut s = String::new();
                while c
                    .peek()
                    .is_some_and(|ch| !matches!(ch, ',' | ']' | '}') && !ch.is_whitespace())
                {
                    s.push(c.next().unwrap());
                }
                s.parse().map(Value::Num).unwrap_or(Value::Other)
            }
            None => Value::Other,
        }
    }
}

fn arb_setpoint() -> impl Strategy<Value = Setpoint> {
    (
        any::<u32>(),
        any::<u64>(),
        any::<[f32; 3]>(),
        any::<[f32; 4]>(),
        any::<[f32; 3]>(),
        any::<[f32; 3]>(),
        any::<f32>(),
    )
        .prop_map(
            |(
                seq,
                t_host_us,
                position,
                orientation,
                linear_velocity,
                angular_velocity,
                gripper,
            )| Setpoint {
                seq,
                t_host_us,
                position,
                orientation,
                linear_velocity,
                angular_velocity,
                gripper,
            },
        )
}

fn arb_state() -> impl Strategy<Value = RobotState> {
    (
        any::<(u32, u64, u32, u64)>(),
        any::<[f32; 3]>(),
        any::<[f32; 4]>(),
        any::<[f32; 7]>(),
        any::<f32>(),
        any::<u32>(),
        0..4u8,
    )
        .prop_map(
            |(
                (seq, t_nuc_us, last_command_seq, last_command_t_host_us),
                position,
                orientation,
                joint_positions,
                gripper,
                errors,
                mode,
            )| {
                RobotState {
                    seq,
                    t_nuc_us,
                    last_command_seq,
                    last_command_t_host_us,
                    position,
                    orientation,
                    joint_positions,
                    gripper,
                    errors: ErrorFlags(errors),
                    mode: [
                        RobotMode::Idle,
                        RobotMode::Tracking,
                        RobotMode::Holding,
                        RobotMode::Error,
                    ][mode as usize],
                    refusal: Refusal::Workspace,
                    refused_setpoints: errors,
                    refused_datagrams: errors.rotate_left(7),
                }
            },
        )
}

/// Bitwise equality, so NaN payloads compare equal to themselves.
fn same_bits<M: serde::Serialize>(a: &M, b: &M) -> bool {
    sealed(a, Direction::HostToNuc) == sealed(b, Direction::HostToNuc)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn setpoints_round_trip(sp in arb_setpoint()) {
        let msg = HostToNuc::Setpoint(sp);
        let mut w = wire(&msg);
        prop_assert!(w.len() <= HOST_TO_NUC_MAX_WIRE);
        let back = decode_h2n(&mut w).unwrap();
        prop_assert!(same_bits(&back, &msg));
    }

    #[test]
    fn states_round_trip(s in arb_state()) {
        let msg = NucToHost::State(s);
        let mut w = wire_n2h(&msg);
        prop_assert!(w.len() <= NUC_TO_HOST_MAX_WIRE);
        let back = decode_n2h(&mut w).unwrap();
        prop_assert!(same_bits(&back, &msg));
    }

    #[test]
    fn random_datagrams_never_panic(mut bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
        let mut copy = bytes.clone();
        let _ = decode_h2n(&mut bytes);
        let _ = decode_n2h(&mut copy);
    }

    #[test]
    fn corrupted_states_are_rejected(s in arb_state(), at in any::<prop::sample::Index>(), flip in 1u8..=255) {
        let mut w = wire_n2h(&NucToHost::State(s));
        let i = at.index(w.len() - 1);
        w[i] ^= flip;
        // A flipped byte is caught (COBS, CRC, and the MAC behind them).
        prop_assert!(decode_n2h(&mut w).is_err());
    }
}
