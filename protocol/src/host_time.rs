//! The host's one time base: monotonic microseconds since the process started. Audio
//! frames (through the edge clock mapping), point clouds and robot states are all stamped
//! on it, so aligning them is a comparison of numbers. The wire's `t_host_us` stamps are on it,
//! and so are the bench emulators' event times (replugs), which the tests hold against host logs.

use std::sync::OnceLock;
use std::time::Instant;

fn epoch() -> Instant {
    static EPOCH: OnceLock<Instant> = OnceLock::new();
    *EPOCH.get_or_init(Instant::now)
}

/// Host time now, in µs.
pub fn now_us() -> u64 {
    epoch().elapsed().as_micros() as u64
}

/// The host time of an `Instant`, in µs (0 for instants before the epoch).
pub fn instant_us(instant: Instant) -> u64 {
    instant.saturating_duration_since(epoch()).as_micros() as u64
}
