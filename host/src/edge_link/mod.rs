//! The host's side of the edge link: from bytes on a serial line to aligned feature frames.
//!
//! - [`session`]: sans-I/O decoding of the edge's stream (hello, frames, heartbeats, pongs),
//!   loss and error accounting.
//! - [`clock`]: edge→host time mapping from ping/pong (offset, drift, residual), fed only by
//!   pongs that answer a ping in flight.
//! - [`ring`]: the bounded ring of the last second of frames, for the policy.
//! - [`serial`]: the link over a serial device, with handshake, reconnection (at another path
//!   too, with `--port auto`), frame times bounded by arrival, and reboot detection.

pub mod clock;
pub mod ring;
pub mod serial;
pub mod session;

pub use clock::{ClockEstimate, ClockMap, PingTracker, PongRejected, MAX_RTT_US};
pub use ring::{FrameRing, TimedFrame, WINDOW_FRAMES};
pub use serial::{
    find_board, Candidate, Discovery, EdgeLink, LinkError, LinkOptions, LinkState, LinkStats,
    REBOOT_BACKSTEP_US,
};
pub use session::{EdgeEvent, EdgeSession, FrameRecord, SessionCounters};
