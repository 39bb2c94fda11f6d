//! The MCU harness: the loop MCU → fault injector → pty, host commands back, unplug and replug
//! (under the same name or the next one), MCU reboots, and messages a test forges into the
//! stream.

use super::inprocess::InProcessMcu;
use super::live::LivePcm;
use super::pty::{point_link, remove_link, Pty, PtyError};
use super::qemu::{QemuMcu, QemuOptions};
use super::Mcu;
use crate::faults::{Chunk, FaultInjector, FaultReport, FaultSpec, LinkPhase};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Audio pace.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pace {
    /// 10 ms of audio per 10 ms.
    Realtime,
    /// As fast as the firmware (and the link) take it.
    Fast,
}

/// How to run the harness.
#[derive(Debug, Clone)]
pub struct HarnessOptions {
    /// 16 kHz mono PCM the microphone plays.
    pub pcm: Vec<i16>,
    /// Run the real firmware under QEMU (else the core in process).
    pub qemu: bool,
    /// Firmware ELF for QEMU.
    pub firmware: PathBuf,
    /// Count instructions under QEMU.
    pub icount: bool,
    /// Audio pace.
    pub pace: Pace,
    /// Repeat the audio forever.
    pub looping: bool,
    /// Faults between MCU and host.
    pub faults: FaultSpec,
    /// A stable symlink to the device node (needed for unplug: the pty changes on replug).
    pub link: Option<PathBuf>,
}

/// What the harness did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HarnessReport {
    /// Faults injected, frames lost to them.
    pub faults: FaultReport,
    /// Bytes delivered to the host.
    pub bytes_to_host: u64,
    /// Bytes the host sent to the MCU.
    pub bytes_from_host: u64,
}

/// Why the harness stopped abnormally.
#[derive(Debug, thiserror::Error)]
pub enum HarnessError {
    /// The device node.
    #[error(transparent)]
    Pty(#[from] PtyError),
    /// QEMU.
    #[error(transparent)]
    Qemu(#[from] super::qemu::QemuError),
    /// A fault this MCU cannot perform.
    #[error("{0}")]
    Unsupported(&'static str),
}

/// Chunks waiting for the host above which the harness stops taking MCU output (the MCU's own
/// queue then fills and it drops frames, as with a host that does not read).
const BACKLOG_LIMIT: usize = 24;
/// Chunks written to the pty that are remembered, to tell which the host never read.
const WRITTEN_HISTORY: usize = 256;
/// How long the device stays after the last byte was read.
const LINGER: Duration = Duration::from_millis(200);
/// The loop's tick.
const TICK: Duration = Duration::from_micros(500);

/// A running MCU harness (the emulated MCU on a pty, with its fault injector); the loop runs on its own thread.
pub struct Harness {
    path: PathBuf,
    report: Arc<Mutex<HarnessReport>>,
    forged: Arc<Mutex<Vec<Vec<u8>>>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<Result<(), HarnessError>>>,
}

impl Harness {
    /// Starts the MCU and exposes it on a pty.
    pub fn start(options: HarnessOptions) -> Result<Self, HarnessError> {
        if options.qemu && options.faults.reboot.is_some() {
            return Err(HarnessError::Unsupported(
                "reboot faults need the in-process MCU (not --qemu)",
            ));
        }
        if options.faults.rename && options.link.is_none() {
            return Err(HarnessError::Unsupported(
                "rename faults need a --link path",
            ));
        }
        let mcu: Box<dyn Mcu> = if options.qemu {
            Box::new(QemuMcu::start(
                options.pcm.clone(),
                &qemu_options(&options),
            )?)
        } else {
            let mcu = InProcessMcu::new(
                options.pcm.clone(),
                options.pace,
                options.looping,
                options.faults.drift_ppm,
            );
            Box::new(mcu)
        };
        Self::launch(mcu, options)
    }

    /// Starts the MCU hearing `pcm` live (the simulated world's audio as it is produced) and
    /// exposes it on a pty; `options.pcm`, `pace` and `looping` do not apply. The harness is
    /// done once the stream is closed and everything was delivered.
    pub fn start_live(options: HarnessOptions, pcm: LivePcm) -> Result<Self, HarnessError> {
        let mcu: Box<dyn Mcu> = if options.qemu {
            Box::new(QemuMcu::start_live(pcm, &qemu_options(&options))?)
        } else {
            Box::new(InProcessMcu::live(pcm, options.faults.drift_ppm))
        };
        Self::launch(mcu, options)
    }

    fn launch(mcu: Box<dyn Mcu>, options: HarnessOptions) -> Result<Self, HarnessError> {
        let pty = Pty::open()?;
        let path = match &options.link {
            Some(link) => {
                point_link(link, pty.path())?;
                link.clone()
            }
            None => pty.path().to_path_buf(),
        };
        let report = Arc::new(Mutex::new(HarnessReport::default()));
        let forged = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let mut runner = Runner {
            forged: forged.clone(),
            next_reboot_us: options
                .faults
                .reboot
                .map_or(u64::MAX, |p| p.as_micros() as u64),
            mcu,
            pty: Some(pty),
            link: options.link.clone(),
            injector: FaultInjector::new(options.faults.clone()),
            backlog: VecDeque::new(),
            front_sent: 0,
            written: VecDeque::new(),
            report: report.clone(),
            counts: HarnessReport::default(),
        };
        let stop_flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("hil-bench".into())
            .spawn(move || runner.run(&stop_flag))
            .expect("spawning the harness thread");
        Ok(Self {
            path,
            report,
            forged,
            stop,
            thread: Some(thread),
        })
    }

    /// The device node for the host (the `--link` path if given).
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }

    /// Sends `msg` to the host as if the MCU had, after what the MCU has queued so far: a
    /// forged or hostile message (a frame stamped in the future, a changed hello, a stray
    /// pong). It passes no fault injection and counts as no MCU frame.
    pub fn forge(&self, msg: &avp_protocol::edge_link::EdgeMsg) {
        let mut buf = [0u8; avp_protocol::edge_link::MAX_WIRE_FRAME];
        if let Ok(n) = avp_protocol::encode(msg, &mut buf) {
            if let Ok(mut q) = self.forged.lock() {
                q.push(buf[..n].to_vec());
            }
        }
    }

    /// What the harness has done so far.
    pub fn report(&self) -> HarnessReport {
        self.report.lock().map(|r| r.clone()).unwrap_or_default()
    }

    /// True once the MCU finished and everything was delivered (or the harness failed).
    pub fn is_done(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    /// Stops the harness and returns its report.
    pub fn stop(mut self) -> Result<HarnessReport, HarnessError> {
        self.stop.store(true, Ordering::Relaxed);
        let result = self
            .thread
            .take()
            .map_or(Ok(()), |t| t.join().unwrap_or(Ok(())));
        result.map(|()| self.report())
    }

    /// Waits for the MCU to finish (audio over, everything delivered).
    pub fn wait(mut self) -> Result<HarnessReport, HarnessError> {
        let result = self
            .thread
            .take()
            .map_or(Ok(()), |t| t.join().unwrap_or(Ok(())));
        result.map(|()| self.report())
    }
}

impl Drop for Harness {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn qemu_options(options: &HarnessOptions) -> QemuOptions {
    QemuOptions {
        firmware: options.firmware.clone(),
        pace: options.pace,
        looping: options.looping,
        icount: options.icount,
        drift_ppm: options.faults.drift_ppm,
    }
}

struct Runner {
    mcu: Box<dyn Mcu>,
    /// Messages to send as if from the MCU ([`Harness::forge`]).
    forged: Arc<Mutex<Vec<Vec<u8>>>>,
    /// Harness time of the next reboot fault.
    next_reboot_us: u64,
    pty: Option<Pty>,
    link: Option<PathBuf>,
    injector: FaultInjector,
    /// Chunks not yet (fully) written to the pty; `front_sent` bytes of the first are.
    backlog: VecDeque<Chunk>,
    front_sent: usize,
    /// Chunks written to the current pty: (stream offset of their end, chunk).
    written: VecDeque<(u64, Chunk)>,
    report: Arc<Mutex<HarnessReport>>,
    counts: HarnessReport,
}

impl Runner {
    fn run(&mut self, stop: &AtomicBool) -> Result<(), HarnessError> {
        let start = Instant::now();
        let mut phase = LinkPhase::Up;
        let mut raw = Vec::new();
        while !stop.load(Ordering::Relaxed) {
            let t_us = start.elapsed().as_micros() as u64;
            let now = self.injector.phase(t_us);
            if now != phase {
                self.transition(phase, now)?;
                phase = now;
            }
            self.maybe_reboot(t_us);
            self.mcu.advance(t_us);
            // Whether the MCU's transmit queue was emptied this round: the run may only end
            // after it was, or a frame queued while the backlog was full would be left behind.
            let mut drained = true;
            match phase {
                LinkPhase::Up if self.backlog.len() < BACKLOG_LIMIT => {
                    raw.clear();
                    self.mcu.take_tx(&mut raw);
                    self.injector.pass(&raw, t_us, &mut self.backlog);
                    self.take_forged();
                }
                LinkPhase::Unplugged => {
                    raw.clear();
                    self.mcu.take_tx(&mut raw);
                    self.injector.swallow(&raw);
                }
                _ => drained = false,
            }
            if phase == LinkPhase::Up {
                self.exchange(t_us);
            }
            self.publish();
            if drained && self.mcu.finished() && self.backlog.is_empty() && self.host_has_read_all()
            {
                // Stay plugged in a moment, as a device would: the host may still be decoding
                // the last bytes it read when the pty would otherwise vanish.
                std::thread::sleep(LINGER);
                break;
            }
            std::thread::sleep(TICK);
        }
        Ok(())
    }

    fn maybe_reboot(&mut self, t_us: u64) {
        if t_us < self.next_reboot_us {
            return;
        }
        let period = self
            .injector
            .spec()
            .reboot
            .map_or(u64::MAX, |p| p.as_micros() as u64);
        self.next_reboot_us = self.next_reboot_us.saturating_add(period);
        if self.mcu.reboot(t_us) {
            let report = self.injector.report_mut();
            report.reboots += 1;
            report
                .reboot_times_us
                .push(avp_protocol::host_time::now_us());
        }
    }

    fn take_forged(&mut self) {
        let forged = self
            .forged
            .lock()
            .map(|mut q| std::mem::take(&mut *q))
            .unwrap_or_default();
        self.backlog.extend(forged.into_iter().map(|bytes| Chunk {
            bytes,
            intact_seq: None,
        }));
    }

    /// Moves bytes both ways between the MCU and the host's pty.
    fn exchange(&mut self, t_us: u64) {
        let Some(pty) = self.pty.as_mut() else { return };
        while let Some(chunk) = self.backlog.front() {
            let sent = pty.write_host(&chunk.bytes[self.front_sent..]);
            self.front_sent += sent;
            self.counts.bytes_to_host += sent as u64;
            if self.front_sent < chunk.bytes.len() {
                break;
            }
            self.front_sent = 0;
            if let Some(chunk) = self.backlog.pop_front() {
                self.written.push_back((self.counts.bytes_to_host, chunk));
                if self.written.len() > WRITTEN_HISTORY {
                    self.written.pop_front();
                }
            }
        }
        let mut buf = [0u8; 512];
        let n = pty.read_host(&mut buf);
        if n > 0 {
            self.mcu.deliver_rx(&buf[..n], t_us);
            self.counts.bytes_from_host += n as u64;
        }
    }

    fn transition(&mut self, from: LinkPhase, to: LinkPhase) -> Result<(), HarnessError> {
        match (from, to) {
            (_, LinkPhase::Unplugged) => {
                // Pulling the cable: the device node vanishes, bytes in flight are lost.
                self.lose_in_flight();
                if let Some(link) = &self.link {
                    remove_link(link);
                }
                self.injector.report_mut().unplugs += 1;
            }
            (LinkPhase::Unplugged, _) => {
                let pty = Pty::open()?;
                if self.injector.spec().rename {
                    if let Some(link) = self.link.as_mut() {
                        *link = next_name(link);
                        self.injector.report_mut().renames.push(link.clone());
                    }
                }
                if let Some(link) = &self.link {
                    point_link(link, pty.path())?;
                }
                self.pty = Some(pty);
                self.injector
                    .report_mut()
                    .replug_times_us
                    .push(avp_protocol::host_time::now_us());
            }
            (_, LinkPhase::Stalled) => self.injector.report_mut().stalls += 1,
            _ => {}
        }
        Ok(())
    }

    fn host_has_read_all(&self) -> bool {
        self.pty.as_ref().is_none_or(|p| p.unread() == 0)
    }

    /// Frames written that the host had not read yet, and frames still queued, are lost
    /// with the pty.
    fn lose_in_flight(&mut self) {
        let unread = self.pty.take().map_or(0, |pty| pty.unread()) as u64;
        let read_up_to = self.counts.bytes_to_host.saturating_sub(unread);
        for (end, chunk) in std::mem::take(&mut self.written) {
            if end > read_up_to {
                self.injector.lost_in_flight(&chunk);
            }
        }
        for chunk in std::mem::take(&mut self.backlog) {
            self.injector.lost_in_flight(&chunk);
        }
        self.front_sent = 0;
    }

    fn publish(&mut self) {
        if let Ok(mut report) = self.report.lock() {
            report.faults = self.injector.report().clone();
            report.bytes_to_host = self.counts.bytes_to_host;
            report.bytes_from_host = self.counts.bytes_from_host;
        }
    }
}

/// The name a re-enumerated device gets: its trailing number plus one (`ttyACM0` →
/// `ttyACM1`; `edge` → `edge1`).
pub fn next_name(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let stem = name.trim_end_matches(|c: char| c.is_ascii_digit());
    let n: u64 = name[stem.len()..].parse().map_or(1, |n: u64| n + 1);
    path.with_file_name(format!("{stem}{n}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_count_up_like_ttys() {
        assert_eq!(next_name(Path::new("/d/ttyACM0")), Path::new("/d/ttyACM1"));
        assert_eq!(next_name(Path::new("/d/ttyACM9")), Path::new("/d/ttyACM10"));
        assert_eq!(next_name(Path::new("/d/edge")), Path::new("/d/edge1"));
    }
}
