//! The serial device node the host opens: a pseudo-terminal in raw mode, which can be
//! unplugged (closed, so the host's reads fail as with a pulled USB cable) and plugged back
//! in (a new pty, with the stable `--link` symlink re-pointed to it).

use nix::fcntl::{fcntl, FcntlArg, OFlag};
use nix::pty::{openpty, OpenptyResult};
use nix::sys::termios::{cfmakeraw, tcgetattr, tcsetattr, SetArg};
use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::{AsFd, AsRawFd, OwnedFd};
use std::path::{Path, PathBuf};

/// Why the device node could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PtyError {
    /// openpty or termios failed.
    #[error("cannot create a pty: {0}")]
    Create(#[from] nix::Error),
    /// The `--link` symlink could not be made.
    #[error("cannot create the link {path}: {source}")]
    Link {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// One pty: the bench holds the master; the host opens [`Pty::path`].
pub struct Pty {
    master: File,
    // Kept open so the pty survives while no host has it open (no EIO on the master, and
    // bytes wait for the host like in a device's buffer).
    _slave: OwnedFd,
    path: PathBuf,
}

impl Pty {
    /// A new raw, non-blocking pty.
    pub fn open() -> Result<Self, PtyError> {
        let OpenptyResult { master, slave } = openpty(None, None)?;
        let mut termios = tcgetattr(slave.as_fd())?;
        cfmakeraw(&mut termios);
        tcsetattr(slave.as_fd(), SetArg::TCSANOW, &termios)?;
        let flags = OFlag::from_bits_truncate(fcntl(master.as_raw_fd(), FcntlArg::F_GETFL)?);
        fcntl(
            master.as_raw_fd(),
            FcntlArg::F_SETFL(flags | OFlag::O_NONBLOCK),
        )?;
        let path = std::fs::read_link(format!("/proc/self/fd/{}", slave.as_raw_fd()))
            .map_err(|_| PtyError::Create(nix::Error::ENOENT))?;
        Ok(Self {
            master: File::from(master),
            _slave: slave,
            path,
        })
    }

    /// The device node the host opens (`/dev/pts/N`).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Bytes the host wrote, if any (never blocks).
    pub fn read_host(&mut self, buf: &mut [u8]) -> usize {
        // WouldBlock (nothing sent) and EIO (no host has the device open) both mean: no bytes.
        self.master.read(buf).unwrap_or_default()
    }

    /// Bytes written that the host has not read yet (they die with the pty on unplug).
    pub fn unread(&self) -> usize {
        let mut n: nix::libc::c_int = 0;
        // SAFETY: FIONREAD on our own slave fd writes one int.
        let rc = unsafe { nix::libc::ioctl(self._slave.as_raw_fd(), nix::libc::FIONREAD, &mut n) };
        if rc == 0 {
            n.max(0) as usize
        } else {
            0
        }
    }

    /// Writes as much of `bytes` as the pty takes now; returns how many (the rest waits: a
    /// host that does not read fills the pty like a device's buffer).
    pub fn write_host(&mut self, bytes: &[u8]) -> usize {
        // WouldBlock (pty full) and a vanished host both mean: nothing taken now.
        self.master.write(bytes).unwrap_or_default()
    }
}

/// Points `link` at `target` atomically (a host opening `link` never sees it missing
/// except while unplugged).
pub fn point_link(link: &Path, target: &Path) -> Result<(), PtyError> {
    let tmp = link.with_extension("avp-tmp");
    let _ = std::fs::remove_file(&tmp);
    let err = |source| PtyError::Link {
        path: link.to_path_buf(),
        source,
    };
    std::os::unix::fs::symlink(target, &tmp).map_err(err)?;
    std::fs::rename(&tmp, link).map_err(err)
}

/// Removes `link` (unplug), ignoring a link that is already gone.
pub fn remove_link(link: &Path) {
    let _ = std::fs::remove_file(link);
}
