//! The bench's stand-ins for the hardware: the emulated MCU behind a pty ([`mcu`], with link
//! faults from [`faults`]) and the emulated NUC over UDP ([`nuc`]).
//!
//! The host opens them exactly as it opens the real board and bridge, so its tests (and the
//! bench in `avp-hil`) run the real host code against them. This crate depends on neither the
//! host nor the bench: both depend on it.

pub mod faults;
pub mod mcu;
pub mod nuc;
