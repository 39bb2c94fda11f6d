//! CMSDK APB UART0 of the MPS2 boards, polled and never blocking (a stalled host must not
//! stall audio capture). QEMU's `-serial pty` turns it into a host device node.

use core::ptr::{read_volatile, write_volatile};

const BASE: usize = 0x4000_4000;
const DATA: usize = BASE;
const STATE: usize = BASE + 0x04;
const CTRL: usize = BASE + 0x08;
const BAUDDIV: usize = BASE + 0x10;

const STATE_TX_FULL: u32 = 1 << 0;
const STATE_RX_FULL: u32 = 1 << 1;
const CTRL_TX_EN: u32 = 1 << 0;
const CTRL_RX_EN: u32 = 1 << 1;

/// The UART, enabled for transmit and receive.
pub struct Uart0(());

impl Uart0 {
    /// Takes over UART0. Call once.
    pub fn new() -> Self {
        // SAFETY: fixed MMIO addresses of the MPS2 memory map; we are the only user.
        unsafe {
            write_volatile(BAUDDIV as *mut u32, 16); // any value >= 16; QEMU ignores the rate
            write_volatile(CTRL as *mut u32, CTRL_TX_EN | CTRL_RX_EN);
        }
        Self(())
    }

    fn state(&self) -> u32 {
        // SAFETY: read-only status register.
        unsafe { read_volatile(STATE as *const u32) }
    }

    /// A received byte, if one is waiting.
    pub fn try_read(&mut self) -> Option<u8> {
        if self.state() & STATE_RX_FULL == 0 {
            return None;
        }
        // SAFETY: reading DATA pops the received byte.
        Some(unsafe { read_volatile(DATA as *const u32) } as u8)
    }

    /// Sends `byte` unless the transmitter is busy; false means try again later.
    pub fn try_write(&mut self, byte: u8) -> bool {
        if self.state() & STATE_TX_FULL != 0 {
            return false;
        }
        // SAFETY: writing DATA queues the byte for transmission.
        unsafe { write_volatile(DATA as *mut u32, u32::from(byte)) };
        true
    }
}
