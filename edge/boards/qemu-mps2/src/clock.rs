//! Edge time from the CMSDK TIMER0, a 32-bit down-counter at the 25 MHz peripheral clock,
//! extended to 64 bits in software (poll it at least every 171 s; the main loop does so
//! every hop).
//!
//! Without `-icount`, QEMU's virtual clock follows the host's, so edge time runs in real
//! time; with `-icount shift=0` one tick is 40 retired instructions. A drift in ppm can be
//! injected to emulate a crystal that runs fast or slow.

use core::ptr::{read_volatile, write_volatile};

const BASE: usize = 0x4000_0000;
const CTRL: usize = BASE;
const VALUE: usize = BASE + 0x04;
const RELOAD: usize = BASE + 0x08;
const TICKS_PER_US: u64 = 25;

/// The edge clock.
pub struct Clock {
    last: u32,
    ticks: u64,
    drift_ppm: i32,
}

impl Clock {
    /// Starts TIMER0 free-running. Call once.
    pub fn start(drift_ppm: i32) -> Self {
        // SAFETY: fixed MMIO addresses of the MPS2 memory map; we are the only user.
        unsafe {
            write_volatile(RELOAD as *mut u32, u32::MAX);
            write_volatile(VALUE as *mut u32, u32::MAX);
            write_volatile(CTRL as *mut u32, 1);
        }
        Self {
            last: u32::MAX,
            ticks: 0,
            drift_ppm,
        }
    }

    /// Timer ticks since start (25 per µs of virtual time).
    pub fn ticks(&mut self) -> u64 {
        // SAFETY: read-only counter register.
        let now = unsafe { read_volatile(VALUE as *const u32) };
        self.ticks += u64::from(self.last.wrapping_sub(now));
        self.last = now;
        self.ticks
    }

    /// Edge time in µs, drift included.
    pub fn now_us(&mut self) -> u64 {
        let us = self.ticks() / TICKS_PER_US;
        let drift = us as i128 * i128::from(self.drift_ppm) / 1_000_000;
        (us as i128 + drift).max(0) as u64
    }
}
