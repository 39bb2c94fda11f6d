//! avp-edge: the audio front end (log-Mel, onsets, quantisation) and the firmware core of every
//! board.
//!
//! `no_std`, no heap, fixed memory: everything is sized at compile time and every function is
//! total (no panics on any input), so the same code runs on the Cortex-M4F firmware and on the
//! host. All arithmetic is plain IEEE-754 f32 (no FMA, no target-specific intrinsics), so a frame
//! computed on x86_64 is bit-identical to one computed on thumbv7em.
//!
//! The per-hop pipeline ([`FrontEnd::push_hop`]):
//! framing (512-sample frames every 160 samples) → periodic Hann → 512-point real FFT → power →
//! 64 Slaney mel bands → dB ([`mel`]) → onset strength and causal peak picking ([`onset`]) →
//! 8-bit quantisation ([`quant`]).
//!
//! ```
//! use avp_edge::{FrontEnd, HOP_LEN};
//!
//! let mut fe = FrontEnd::new();
//! let hop = [0i16; HOP_LEN]; // 160 samples = 10 ms
//! for j in 0..4 {
//!     let out = fe.push_hop(&hop);
//!     // Frame 0 needs samples 0..512, complete after the fourth hop (j = 3).
//!     assert_eq!(out.is_some(), j == 3);
//! }
//! ```
#![cfg_attr(not(any(feature = "std", test)), no_std)]
#![deny(missing_docs)]
// MCU rule: no panicking paths in the library (tests may index and unwrap freely).
#![cfg_attr(
    not(test),
    deny(
        clippy::indexing_slicing,
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic
    )
)]

pub mod firmware;
pub mod frontend;
pub mod mel;
#[cfg(any(feature = "std", test))]
pub mod mel_scale;
pub mod onset;
pub mod profile;
mod tables;

/// The wire's 8-bit mel and 16-bit onset-strength codes; their definition is the protocol's
/// (`avp_protocol::quant`), which every decoder shares.
pub use avp_protocol::quant;
pub use frontend::{Features, FrontEnd};
pub use tables::MEL_CENTRES_HZ;

/// Centre frequency (Hz) of mel band `k` ([`MEL_CENTRES_HZ`]); past the last band, the last.
pub fn mel_band_centre_hz(k: usize) -> f64 {
    MEL_CENTRES_HZ
        .get(k)
        .or(MEL_CENTRES_HZ.last())
        .copied()
        .unwrap_or(0.0)
}

/// Sample rate of the PCM input, in Hz.
pub const SAMPLE_RATE_HZ: u32 = 16_000;
/// Analysis frame length in samples (32 ms).
pub const FRAME_LEN: usize = 512;
/// Hop between frames in samples (10 ms); also the size of one input block.
pub const HOP_LEN: usize = 160;
/// Number of mel bands per frame (the wire's `avp_protocol::N_MELS`, 64).
pub const N_MELS: usize = avp_protocol::N_MELS;
const _: () = assert!(
    N_MELS == 64,
    "the mel tables in build.rs are generated for 64 bands"
);
/// Number of power-spectrum bins of a real FFT of `FRAME_LEN` samples (DC..Nyquist).
pub const N_BINS: usize = FRAME_LEN / 2 + 1;
/// Duration of one hop in microseconds (exact: 160 / 16 000 s = 10 ms).
pub const HOP_US: u64 = 10_000;
/// How long one analysis frame lasts in microseconds, its first sample to its last (32 ms): a
/// frame stamped with its first sample is heard whole this much later.
pub const FRAME_US: u64 = FRAME_LEN as u64 * 1_000_000 / SAMPLE_RATE_HZ as u64;
