//! The host's side of the edge link: from bytes on a serial line to aligned feature frames.
//!
//! - [`session`]: sans-I/O decoding of the edge's stream (hello, frames, heartbeats, pongs),
//!   loss and error accounting.
//! - [`clock`]: edge→host time mapping from ping/pong (offset, drift, residual).
//! - [`ring`]: the bounded ring of the last second of frames, for the policy.
//! - [`serial`]: the link over a serial device, with handshake and reconnection.

pub mod clock;
pub mod ring;
pub mod serial;
pub mod session;

pub use clock::{ClockEstimate, ClockMap};
pub use ring::{FrameRing, TimedFrame, WINDOW_FRAMES};
pub use serial::{find_board, EdgeLink, LinkError, LinkOptions, LinkState, LinkStats};
pub use session::{EdgeEvent, EdgeSession, FrameRecord, SessionCounters};
