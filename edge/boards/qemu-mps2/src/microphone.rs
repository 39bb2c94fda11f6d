//! The emulated microphone: 16-bit little-endian PCM that the bench appends, at real-time
//! pace, to a host file which the firmware polls through semihosting.
//!
//! Why a growing regular file and not a FIFO or UART1: QEMU's UART receive path is too slow
//! for 32 kB/s, and a semihosting read blocks the whole machine (QEMU holds its global lock,
//! so not even UART0 bytes arrive) until a FIFO has data. A read at the end of a regular file
//! returns at once with nothing, so the firmware can sleep until its next tick instead. The
//! bench marks the end of the audio by creating `PATH.end`.

use avp_edge::HOP_LEN;
use cortex_m_semihosting::syscall;

const HOP_BYTES: usize = HOP_LEN * 2;
const MODE_READ_BINARY: usize = 1;
const PATH_MAX: usize = 255;

/// What a poll of the microphone gave.
pub enum Poll {
    /// A full hop of samples.
    Hop([i16; HOP_LEN]),
    /// No full hop yet.
    Pending,
}

/// An open PCM stream.
pub struct Microphone {
    fd: usize,
    buf: [u8; HOP_BYTES],
    filled: usize,
    /// `PATH.end`, NUL-terminated, and its length.
    end_marker: [u8; PATH_MAX + 1],
    end_marker_len: usize,
}

/// Opens a host file; `None` if the host refuses.
fn open(path: &[u8]) -> Option<usize> {
    let mut z = [0u8; PATH_MAX + 1];
    z.get_mut(..path.len())?.copy_from_slice(path);
    // SAFETY: `z` is NUL-terminated (path.len() <= PATH_MAX checked by `get_mut`).
    let fd = unsafe { syscall!(OPEN, z.as_ptr(), MODE_READ_BINARY, path.len()) } as isize;
    (fd >= 0).then_some(fd as usize)
}

fn close(fd: usize) {
    // SAFETY: closes a handle we opened.
    unsafe { syscall!(CLOSE, fd) };
}

impl Microphone {
    /// Opens `path` (a host path).
    pub fn open(path: &[u8]) -> Option<Self> {
        let fd = open(path)?;
        let mut end_marker = [0u8; PATH_MAX + 1];
        let end_marker_len = path.len() + 4;
        end_marker.get_mut(..path.len())?.copy_from_slice(path);
        end_marker
            .get_mut(path.len()..end_marker_len)?
            .copy_from_slice(b".end");
        Some(Self {
            fd,
            buf: [0; HOP_BYTES],
            filled: 0,
            end_marker,
            end_marker_len,
        })
    }

    /// Reads what is there, never waiting.
    pub fn poll(&mut self) -> Poll {
        let want = HOP_BYTES - self.filled;
        let dst = self.buf[self.filled..].as_mut_ptr();
        // SAFETY: `dst` has `want` writable bytes; SYS_READ returns the count NOT read.
        let not_read = unsafe { syscall!(READ, self.fd, dst, want) };
        let got = want.saturating_sub(not_read);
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

    /// True once the bench created the end marker (it does so after its last write, so
    /// poll until `Pending` once more before concluding the audio is over).
    pub fn end_marked(&self) -> bool {
        match open(&self.end_marker[..self.end_marker_len]) {
            Some(fd) => {
                close(fd);
                true
            }
            None => false,
        }
    }
}
