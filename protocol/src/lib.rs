//! The avp wire protocol: every message that crosses a wire, how it is framed, and its version.
//!
//! Shared verbatim by the MCU firmware (`no_std`, no heap) and the host, in the style of a
//! postcard-rpc ICD crate: the types *are* the contract. The byte-level description for
//! implementers in other languages is `protocol/README.md`; a unit test keeps its example
//! frame identical to what [`encode`] produces.
//!
//! - [`framing`]: `[version] ‖ postcard(msg) ‖ CRC-32C` → COBS → `0x00`, generic over any
//!   serde message; the streaming [`Decoder`] with resynchronisation and error counters.
//! - [`edge_link`]: the edge (MCU) ↔ host messages.
//! - [`seq`]: [`SeqTracker`], frame-loss accounting from sequence numbers; [`CommandSeq`],
//!   strictly increasing command numbers.
//! - [`nuc_link`]: the host ↔ NUC messages over UDP; with the `auth` feature,
//!   `nuc_link::auth`, their authenticated datagrams (HMAC-SHA256).
//! - [`cloud_stream`]: the bench's point clouds to the host over TCP (length-prefixed frames,
//!   decoded in place).
//! - `host_time` (feature `std`): the host's clock, on which the wire's `t_host_us` stamps are.
//!
//! And the numbers every side must agree on, each defined here once:
//! - [`layout`]: the 10-D state/action layout (widths, index ranges; with feature `pose` the
//!   6-D rotation conversion);
//! - [`quant`]: the wire's 8-bit log-Mel and 16-bit onset-strength codes;
//! - [`panda`]: the Franka Panda's Cartesian limits;
//! - [`rng`]: SplitMix64, the workspace's one seeded generator.
//!
//! ```
//! use avp_protocol::edge_link::{EdgeMsg, EdgeMsgDecoder, FeatureFrame, MAX_WIRE_FRAME};
//! use avp_protocol::{encode, N_MELS};
//!
//! // Edge: one frame into a stack buffer sized for the link's largest frame.
//! let frame = FeatureFrame { seq: 7, t_edge_us: 70_000, mel: [0; N_MELS], onset_strength: 0, onset: false };
//! let mut out = [0u8; MAX_WIRE_FRAME];
//! let n = encode(&EdgeMsg::Frame(frame.clone()), &mut out).unwrap();
//!
//! // Host: bytes in any chunking; each complete frame comes out as a message or an error.
//! let mut rx = EdgeMsgDecoder::new();
//! let mut got = None;
//! rx.feed(&out[..n], |msg| got = Some(msg));
//! assert_eq!(got, Some(Ok(EdgeMsg::Frame(frame))));
//! assert_eq!(rx.counters().frames_ok, 1);
//! ```
#![cfg_attr(not(feature = "std"), no_std)]
#![warn(missing_docs)]

pub mod cloud_stream;
pub mod edge_link;
pub mod framing;
// Here rather than in the host so the bench's emulators stamp on the very clock the host logs
// with, without depending on the host.
#[cfg(feature = "std")]
pub mod host_time;
pub mod layout;
pub mod nuc_link;
pub mod panda;
pub mod quant;
pub mod rng;
pub mod seq;

mod fixed_bytes;

pub use framing::{
    decode_frame, encode, encode_versioned, DecodeCounters, Decoder, EncodeError, FrameError,
};
pub use seq::{CommandSeq, SeqCounters, SeqEvent, SeqTracker};

/// The edge link's protocol version: the first byte of every edge-link frame body and a field
/// of [`edge_link::Hello`]. The host ↔ NUC link has its own, [`nuc_link::NUC_LINK_VERSION`].
///
/// Bump it on *any* change to the framing or to a message (field order, types, variants):
/// postcard is not self-describing, so peers of different versions cannot parse each other.
pub const PROTOCOL_VERSION: u8 = 1;

/// Number of mel bands in a [`edge_link::FeatureFrame`] (fixed by the audio front end).
pub const N_MELS: usize = 64;
