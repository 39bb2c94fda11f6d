//! The emulated microphone: 16-bit little-endian PCM read through semihosting from a file or
//! FIFO that the bench writes at real-time pace. (QEMU's UART receive path is too slow for
//! 32 kB/s; semihosting reads from a FIFO are far faster.)
//!
//! Reads return what is available, so the main loop never waits longer than the bench's
//! write granularity and can answer the host in between.

use avp_edge::HOP_LEN;
use cortex_m_semihosting::syscall;

const HOP_BYTES: usize = HOP_LEN * 2;
const MODE_READ_BINARY: usize = 1;

/// What a poll of the microphone gave.
pub enum Poll {
    /// A full hop of samples.
    Hop([i16; HOP_LEN]),
    /// Part of a hop so far.
    Pending,
    /// The bench closed the stream.
    Ended,
}

/// An open PCM stream.
pub struct Microphone {
    fd: usize,
    buf: [u8; HOP_BYTES],
    filled: usize,
}

impl Microphone {
    /// Opens `path` (a host path; `None` when the host refused).
    pub fn open(path: &[u8]) -> Option<Self> {
        let mut z = [0u8; 256];
        let name = z.get_mut(..path.len())?;
        name.copy_from_slice(path);
        // SAFETY: `z` is NUL-terminated (path.len() < 256 checked by `get_mut`).
        let fd = unsafe { syscall!(OPEN, z.as_ptr(), MODE_READ_BINARY, path.len()) } as isize;
        (fd >= 0).then_some(Self { fd: fd as usize, buf: [0; HOP_BYTES], filled: 0 })
    }

    /// Reads what is available (blocking only while the stream is empty).
    pub fn poll(&mut self) -> Poll {
        let want = HOP_BYTES - self.filled;
        let dst = self.buf[self.filled..].as_mut_ptr();
        // SAFETY: `dst` has `want` writable bytes; SYS_READ returns the count NOT read.
        let not_read = unsafe { syscall!(READ, self.fd, dst, want) };
        let got = want.saturating_sub(not_read);
        if got == 0 {
            return Poll::Ended;
        }
        self.filled += got;
        if self.filled < HOP_BYTES {
            return Poll::Pending;
        }
        self.filled = 0;
        let mut hop = [0i16; HOP_LEN];
        for (s, b) in hop.iter_mut().zip(self.buf.chunks_exact(2)) {
            *s = i16::from_le_bytes([b[0], b[1]]);
        }
        Poll::Hop(hop)
    }
}
