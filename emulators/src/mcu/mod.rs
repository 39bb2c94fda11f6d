//! The emulated MCU behind a serial device node (`avp-hil mcu` runs one).
//!
//! The MCU is either the firmware core running in process ([`inprocess`]) or the real
//! firmware ELF under QEMU ([`qemu`]). Either way its UART output passes through the
//! [`crate::faults`] injector to a pty ([`pty`]) that the host opens exactly as it opens the
//! real board; [`harness`] runs that loop. The microphone plays a recording, or a [`live`]
//! stream (the simulated world's audio in real time).

pub mod harness;
pub mod inprocess;
pub mod live;
pub mod pty;
pub mod qemu;

pub use harness::{Harness, HarnessOptions, HarnessReport, Pace};
pub use live::LivePcm;

/// The edge side of the cable, whatever runs it.
pub trait Mcu: Send {
    /// Lets the MCU run up to bench time `t_us` (µs since the bench started): audio capture
    /// and processing go on whether or not the link moves bytes.
    fn advance(&mut self, t_us: u64);
    /// Appends what the MCU's UART sent since the last call.
    fn take_tx(&mut self, out: &mut Vec<u8>);
    /// Delivers bytes from the host to the MCU's UART.
    fn deliver_rx(&mut self, bytes: &[u8], t_us: u64);
    /// True once the audio is over and the MCU has sent everything.
    fn finished(&mut self) -> bool;
    /// Reboots the MCU at bench time `t_us` (its clock and frame numbering restart); false
    /// where this MCU cannot.
    fn reboot(&mut self, _t_us: u64) -> bool {
        false
    }
}
