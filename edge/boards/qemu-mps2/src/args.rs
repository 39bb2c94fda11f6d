//! The bench's settings, passed as the semihosting command line
//! (`-semihosting-config arg=avp,arg=pcm=PATH,arg=icount,arg=drift_ppm=N`).

use cortex_m_semihosting::syscall1;

/// Parsed settings.
pub struct Args {
    buf: [u8; 256],
    pcm: (usize, usize),
    /// QEMU runs with `-icount shift=0`: timer ticks count instructions.
    pub icount: bool,
    /// Emulated crystal error of the edge clock.
    pub drift_ppm: i32,
    /// Print a per-stage cost breakdown at the end of the audio.
    pub profile: bool,
}

impl Args {
    /// Reads the command line from the host.
    pub fn read() -> Self {
        let mut args = Self {
            buf: [0; 256],
            pcm: (0, 0),
            icount: false,
            drift_ppm: 0,
            profile: false,
        };
        let mut block = [args.buf.as_mut_ptr() as usize, args.buf.len() - 1];
        // SAFETY: the block points at our buffer; the host writes at most its length and
        // updates the block's length field (so pass the block itself, via `syscall1`).
        let failed = unsafe { syscall1!(GET_CMDLINE, block.as_mut_ptr()) } != 0;
        let len = if failed {
            0
        } else {
            block[1].min(args.buf.len())
        };
        let mut start = 0;
        for end in 0..=len {
            if end == len || args.buf[end] == b' ' {
                args.parse_token(start, end);
                start = end + 1;
            }
        }
        args
    }

    fn parse_token(&mut self, start: usize, end: usize) {
        let token = &self.buf[start..end];
        if token == b"icount" {
            self.icount = true;
        } else if token == b"profile" {
            self.profile = true;
        } else if let Some(path) = token.strip_prefix(b"pcm=") {
            self.pcm = (end - path.len(), end);
        } else if let Some(ppm) = token.strip_prefix(b"drift_ppm=") {
            // A malformed figure means no drift, as if the argument were absent.
            self.drift_ppm = core::str::from_utf8(ppm)
                .ok()
                .and_then(|s| s.parse::<i32>().ok())
                .unwrap_or(0);
        }
    }

    /// The PCM stream's host path.
    pub fn pcm_path(&self) -> &[u8] {
        &self.buf[self.pcm.0..self.pcm.1]
    }
}
