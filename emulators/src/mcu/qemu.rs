//! The real firmware under `qemu-system-arm -machine mps2-an386`: UART0 on a QEMU pty that
//! the bench relays, the microphone a growing file that the firmware polls with semihosting
//! (see the board's `microphone.rs` for why not a FIFO), fed at real-time pace or all at
//! once. The bench starts, supervises and cleans up QEMU.

use super::harness::Pace;
use super::live::LivePcm;
use super::Mcu;
use avp_edge::HOP_LEN;
use std::fs::File;
use std::io::{BufRead, BufReader, ErrorKind, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The firmware ELF as `cargo xtask firmware` builds it.
pub fn default_firmware() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../edge/boards/qemu-mps2/target/thumbv7em-none-eabihf/release/avp-qemu-mps2")
}

/// Why QEMU could not be started.
#[derive(Debug, thiserror::Error)]
pub enum QemuError {
    /// No QEMU on PATH.
    #[error(
        "qemu-system-arm not found: run `cargo xtask setup` (or `apt-get install qemu-system-arm`)"
    )]
    Missing,
    /// No firmware ELF.
    #[error("firmware {0} not found: build it with `cargo xtask firmware`")]
    NoFirmware(PathBuf),
    /// Starting or talking to QEMU failed.
    #[error("QEMU: {0}")]
    Io(String),
}

/// PCM written per FIFO write: 1 ms, so the firmware never waits long between UART polls.
const CHUNK_SAMPLES: usize = 16;

/// QEMU running the firmware.
pub struct QemuMcu {
    child: Child,
    uart: File,
    _workdir: tempfile::TempDir,
    /// Where the firmware's defmt log (semihosting output) goes.
    pub log: PathBuf,
    feeder: Option<std::thread::JoinHandle<()>>,
    stop: Arc<AtomicBool>,
}

/// How to run QEMU.
pub struct QemuOptions {
    /// Firmware ELF.
    pub firmware: PathBuf,
    /// Pace of the microphone.
    pub pace: Pace,
    /// Repeat the audio forever.
    pub looping: bool,
    /// Count instructions (`-icount shift=0`): heartbeat costs are then instructions.
    pub icount: bool,
    /// Emulated edge clock error, ppm.
    pub drift_ppm: i32,
}

/// What the microphone file is fed from.
enum Feed {
    /// A recording, at the options' pace.
    Recorded(Vec<i16>),
    /// A live stream, appended as it arrives.
    Live(LivePcm),
}

impl QemuMcu {
    /// Starts QEMU with the firmware and begins feeding `pcm` (16 kHz mono).
    pub fn start(pcm: Vec<i16>, options: &QemuOptions) -> Result<Self, QemuError> {
        Self::launch(Feed::Recorded(pcm), options)
    }

    /// Starts QEMU with the firmware hearing `pcm` live (the options' pace and looping do not
    /// apply: the stream's producer sets the pace).
    pub fn start_live(pcm: LivePcm, options: &QemuOptions) -> Result<Self, QemuError> {
        Self::launch(Feed::Live(pcm), options)
    }

    fn launch(feed: Feed, options: &QemuOptions) -> Result<Self, QemuError> {
        let qemu = which("qemu-system-arm").ok_or(QemuError::Missing)?;
        if !options.firmware.is_file() {
            return Err(QemuError::NoFirmware(options.firmware.clone()));
        }
        let io = |e: std::io::Error| QemuError::Io(e.to_string());
        let workdir = tempfile::Builder::new()
            .prefix("avp-qemu")
            .tempdir()
            .map_err(io)?;
        let stream = workdir.path().join("pcm.raw");
        std::fs::write(&stream, b"").map_err(io)?;
        let log = workdir.path().join("firmware.defmt");
        let mut child = spawn_qemu(&qemu, options, &stream, &log).map_err(io)?;
        let uart_path = read_pty_path(&mut child)?;
        let uart = open_raw(&uart_path).map_err(io)?;
        let stop = Arc::new(AtomicBool::new(false));
        let feeder = match feed {
            Feed::Recorded(pcm) => spawn_feeder(
                stream,
                pcm,
                options.pace,
                options.looping,
                options.drift_ppm,
                stop.clone(),
            ),
            Feed::Live(pcm) => spawn_live_feeder(stream, pcm, stop.clone()),
        };
        Ok(Self {
            child,
            uart,
            _workdir: workdir,
            log,
            feeder: Some(feeder),
            stop,
        })
    }
}

fn which(program: &str) -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|p| p.join(program))
            .find(|p| p.is_file())
    })
}

fn spawn_qemu(qemu: &Path, o: &QemuOptions, stream: &Path, log: &Path) -> std::io::Result<Child> {
    let mut semihosting = format!(
        "enable=on,target=native,chardev=semilog,arg=avp,arg=pcm={},arg=drift_ppm={}",
        stream.display(),
        o.drift_ppm
    );
    let mut cmd = Command::new(qemu);
    cmd.args([
        "-machine",
        "mps2-an386",
        "-cpu",
        "cortex-m4",
        "-display",
        "none",
        "-monitor",
        "none",
    ])
    .args(["-serial", "pty"])
    .args([
        "-chardev",
        &format!("file,id=semilog,path={}", log.display()),
    ]);
    if o.icount {
        semihosting.push_str(",arg=icount");
        cmd.args(["-icount", "shift=0,align=off,sleep=off"]);
    }
    cmd.args(["-semihosting-config", &semihosting])
        .arg("-kernel")
        .arg(&o.firmware)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    // QEMU must not outlive the bench, however the bench ends (a kill skips Drop).
    // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        use std::os::unix::process::CommandExt;
        cmd.pre_exec(|| {
            nix::libc::prctl(nix::libc::PR_SET_PDEATHSIG, nix::libc::SIGKILL);
            Ok(())
        });
    }
    cmd.spawn()
}

/// QEMU announces the pty on stdout: "char device redirected to /dev/pts/N (label serial0)".
fn read_pty_path(child: &mut Child) -> Result<PathBuf, QemuError> {
    if let Some(stderr) = child.stderr.take() {
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                tracing::warn!("qemu: {line}");
            }
        });
    }
    let stdout = child
        .stdout
        .take()
        .ok_or_else(|| QemuError::Io("no stdout".into()))?;
    let mut lines = BufReader::new(stdout).lines();
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        let Some(Ok(line)) = lines.next() else { break };
        if let Some(rest) = line.split("redirected to ").nth(1) {
            let path = rest.split_whitespace().next().unwrap_or_default();
            // Keep draining QEMU's stdout so it never blocks on a full pipe.
            std::thread::spawn(move || lines.for_each(drop));
            return Ok(PathBuf::from(path));
        }
    }
    let _ = child.kill();
    Err(QemuError::Io("QEMU did not report its serial pty".into()))
}

fn open_raw(path: &Path) -> std::io::Result<File> {
    use std::os::unix::fs::OpenOptionsExt;
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(nix::libc::O_NONBLOCK | nix::libc::O_NOCTTY)
        .open(path)?;
    let mut termios = nix::sys::termios::tcgetattr(&file)?;
    nix::sys::termios::cfmakeraw(&mut termios);
    nix::sys::termios::tcsetattr(&file, nix::sys::termios::SetArg::TCSANOW, &termios)?;
    Ok(file)
}

/// Appends the PCM to the stream file, 1 ms per write at real-time pace (scaled by the edge
/// clock's drift: the microphone runs on the edge's crystal) or all at once in fast mode,
/// then creates `PATH.end`. Returns when done or when told to stop.
fn spawn_feeder(
    path: PathBuf,
    pcm: Vec<i16>,
    pace: Pace,
    looping: bool,
    drift_ppm: i32,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let Ok(mut file) = std::fs::OpenOptions::new().append(true).open(&path) else {
            return;
        };
        let bytes: Vec<u8> = pcm.iter().flat_map(|s| s.to_le_bytes()).collect();
        let whole = bytes.len() / (HOP_LEN * 2) * (HOP_LEN * 2);
        let chunk = if pace == Pace::Realtime {
            CHUNK_SAMPLES * 2
        } else {
            whole.max(1)
        };
        let rate = 1.0 + f64::from(drift_ppm) * 1e-6;
        let start = Instant::now();
        let mut sent = 0usize;
        loop {
            for piece in bytes[..whole].chunks(chunk) {
                if stop.load(Ordering::Relaxed) {
                    return;
                }
                if pace == Pace::Realtime {
                    let due = Duration::from_secs_f64(sent as f64 / 2.0 / 16_000.0 / rate);
                    if let Some(wait) = due.checked_sub(start.elapsed()) {
                        std::thread::sleep(wait);
                    }
                }
                if file.write_all(piece).is_err() {
                    return;
                }
                sent += piece.len();
            }
            if !looping || whole == 0 {
                break;
            }
        }
        let _ = std::fs::write(end_marker(&path), b"");
    })
}

/// Appends whatever the live stream has delivered, every millisecond, until it is over (then
/// creates `PATH.end`) or told to stop.
fn spawn_live_feeder(
    path: PathBuf,
    pcm: LivePcm,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let Ok(mut file) = std::fs::OpenOptions::new().append(true).open(&path) else {
            return;
        };
        let mut samples = Vec::new();
        while !stop.load(Ordering::Relaxed) {
            samples.clear();
            pcm.drain_into(&mut samples);
            let bytes: Vec<u8> = samples.iter().flat_map(|s| s.to_le_bytes()).collect();
            if file.write_all(&bytes).is_err() {
                return;
            }
            if pcm.is_over() {
                let _ = std::fs::write(end_marker(&path), b"");
                return;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    })
}

fn end_marker(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".end");
    PathBuf::from(name)
}

impl Mcu for QemuMcu {
    fn advance(&mut self, _t_us: u64) {}

    fn take_tx(&mut self, out: &mut Vec<u8>) {
        let mut buf = [0u8; 4096];
        loop {
            match self.uart.read(&mut buf) {
                Ok(0) => return,
                Ok(n) => out.extend_from_slice(&buf[..n]),
                Err(e) if e.kind() == ErrorKind::WouldBlock => return,
                Err(_) => return,
            }
        }
    }

    fn deliver_rx(&mut self, bytes: &[u8], _t_us: u64) {
        let _ = self.uart.write_all(bytes);
    }

    fn finished(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(Some(_)))
    }
}

impl Drop for QemuMcu {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        self.stop.store(true, Ordering::Relaxed);
        if let Some(feeder) = self.feeder.take() {
            let _ = feeder.join();
        }
    }
}
