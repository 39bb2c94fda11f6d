//! The edge link over a serial device (the XIAO's USB CDC-ACM port, or the bench's pty):
//! handshake, background reading, clock pings, and reconnection after an unplug.
//!
//! Rules the reader keeps:
//! - A frame's host time is its clock-mapped edge time, capped at the time it was read (an
//!   edge clock ahead of the map is counted in [`LinkStats::future_frames`]), and never
//!   earlier than the frame before it (a refit of the clock map that moves it back is counted
//!   in [`LinkStats::frames_held_back`]): readers search the ring by host time.
//! - Only pongs that answer a ping in flight, within [`MAX_RTT_US`], enter the clock map.
//! - An edge reboot (its numbering restarts, or its clock falls more than
//!   [`REBOOT_BACKSTEP_US`] behind the map) restarts the clock map.
//! - With [`LinkOptions::discovery`] (`--port auto`), a device that does not come back at
//!   its old path is looked for among the candidates and taken only once its hello shows the
//!   same board.
//!
//! [`MAX_RTT_US`]: super::clock::MAX_RTT_US

use super::clock::{ClockEstimate, ClockMap, PingTracker, PongRejected};
use super::ring::{FrameRing, TimedFrame};
use super::session::{EdgeEvent, EdgeSession, SessionCounters};
use avp_protocol::edge_link::{Heartbeat, Hello, HostMsg, Ping, MAX_WIRE_FRAME};
use avp_protocol::host_time;
use avp_protocol::PROTOCOL_VERSION;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// USB vendor id of avp edge boards (pid.codes, the open-source hardware VID).
pub const USB_VID: u16 = 0x1209;
/// USB product id of avp edge boards.
pub const USB_PID: u16 = 0xA7E0;

/// Why the link could not be used.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The device could not be opened.
    #[error("cannot open {port}: {reason}")]
    Open { port: String, reason: String },
    /// The device answered nothing we could read as a hello.
    #[error("no hello from {port} within {seconds:.1} s (is it an avp edge?)")]
    NoHello { port: String, seconds: f64 },
    /// The edge speaks another protocol version.
    #[error(
        "the edge speaks protocol version {edge}, this host speaks {host}: update one of them"
    )]
    Version { edge: u8, host: u8 },
    /// `--port auto` found no board, or several.
    #[error("{0}")]
    Discovery(String),
    /// Writing to the device failed.
    #[error("write to the edge failed: {0}")]
    Write(std::io::Error),
    /// A candidate device answered as another board.
    #[error("{port} is a {board:?} board, not the {want:?} this link was talking to")]
    Identity {
        port: String,
        board: String,
        want: String,
    },
}

/// How far behind the clock map's prediction an edge timestamp may fall before it means the
/// edge rebooted, µs: far beyond what its transmit queue or a stalled link can delay a frame.
pub const REBOOT_BACKSTEP_US: u64 = 5_000_000;

/// How `--port auto` finds the board, at start and again when it re-enumerates.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Discovery {
    /// USB serial ports with the avp vendor and product id ([`USB_VID`]:[`USB_PID`]).
    Usb,
    /// Device nodes in `dir` whose names start with `prefix` (a `/dev/serial/by-id`-style
    /// folder, or the bench's links).
    Dir {
        /// The folder.
        dir: PathBuf,
        /// The name prefix.
        prefix: String,
    },
}

/// One device `--port auto` could mean.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Candidate {
    /// Its path.
    pub path: String,
    /// Its USB serial number, where the system reports one.
    pub serial: Option<String>,
}

impl Discovery {
    /// The devices that could be the board, sorted by path.
    pub fn candidates(&self) -> Result<Vec<Candidate>, LinkError> {
        let mut out = match self {
            Discovery::Usb => serialport::available_ports()
                .map_err(|e| LinkError::Discovery(format!("cannot list serial ports: {e}")))?
                .into_iter()
                .filter_map(|p| match p.port_type {
                    serialport::SerialPortType::UsbPort(usb)
                        if usb.vid == USB_VID && usb.pid == USB_PID =>
                    {
                        Some(Candidate {
                            path: p.port_name,
                            serial: usb.serial_number,
                        })
                    }
                    _ => None,
                })
                .collect::<Vec<_>>(),
            Discovery::Dir { dir, prefix } => std::fs::read_dir(dir)
                .map_err(|e| LinkError::Discovery(format!("cannot list {}: {e}", dir.display())))?
                .filter_map(Result::ok)
                .filter(|e| e.file_name().to_string_lossy().starts_with(prefix.as_str()))
                .map(|e| Candidate {
                    path: e.path().to_string_lossy().into_owned(),
                    serial: None,
                })
                .collect(),
        };
        out.sort_by(|a, b| a.path.cmp(&b.path));
        Ok(out)
    }

    /// The one device there is now (none or several is an error that names them).
    pub fn find_one(&self) -> Result<Candidate, LinkError> {
        let found = self.candidates()?;
        match found.as_slice() {
            [one] => Ok(one.clone()),
            [] => Err(LinkError::Discovery(match self {
                Discovery::Usb => format!(
                    "no avp edge board found (USB {USB_VID:04x}:{USB_PID:04x}); pass --port DEV"
                ),
                Discovery::Dir { dir, prefix } => {
                    format!("no device {prefix}* in {}", dir.display())
                }
            })),
            many => Err(LinkError::Discovery(format!(
                "several avp edge boards found, pick one with --port: {}",
                many.iter()
                    .map(|c| c.path.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))),
        }
    }
}

/// How often the link repeats its hello request and start command while it waits.
const HELLO_REPEAT: Duration = Duration::from_millis(200);

/// How to run the link.
#[derive(Debug, Clone)]
pub struct LinkOptions {
    /// Device path (a pty, /dev/ttyACM0, or a stable symlink to either).
    pub port: String,
    /// Time between clock pings.
    pub ping_interval: Duration,
    /// How long to wait for the hello after opening.
    pub hello_timeout: Duration,
    /// Longest wait between reconnection attempts.
    pub max_backoff: Duration,
    /// Frames [`LinkState::ring`] keeps (the policy needs its audio window; a recorder or a
    /// test that reads less often than frames arrive needs more).
    pub ring_frames: usize,
    /// Where to look for the board when it does not come back at `port` (`--port auto`);
    /// `None` waits for `port` only.
    pub discovery: Option<Discovery>,
    /// The board's USB serial number, when discovery reported one: a re-enumerated device
    /// with another serial number is another board.
    pub serial: Option<String>,
}

impl LinkOptions {
    /// Defaults for `port`: ping every 50 ms (the clock map keeps the fastest exchange per
    /// second, so more pings mean a tighter bound), 2 s for the hello, back off up to 0.5 s.
    pub fn new(port: impl Into<String>) -> Self {
        Self {
            port: port.into(),
            ping_interval: Duration::from_millis(50),
            hello_timeout: Duration::from_secs(2),
            max_backoff: Duration::from_millis(500),
            ring_frames: super::WINDOW_FRAMES,
            discovery: None,
            serial: None,
        }
    }

    /// `--port auto`: the one board `discovery` finds now, found again by it after a loss.
    pub fn auto(discovery: Discovery) -> Result<Self, LinkError> {
        let found = discovery.find_one()?;
        let mut options = Self::new(found.path);
        options.serial = found.serial;
        options.discovery = Some(discovery);
        Ok(options)
    }
}

/// Link statistics beyond the session's counters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LinkStats {
    /// Frames received.
    pub frames: u64,
    /// Times the device went away and came back.
    pub reconnects: u64,
    /// Host time of the last disconnect and of the reconnect after it, µs.
    pub last_outage_us: Option<(u64, u64)>,
    /// Host time of every reconnection, µs.
    pub reconnect_times_us: Vec<u64>,
    /// Host time of the newest frame, µs.
    pub last_frame_host_us: Option<u64>,
    /// Frames whose mapped edge time was later than their arrival (stamped at arrival).
    pub future_frames: u64,
    /// Frames whose mapped edge time fell before the previous frame's host time, after a refit
    /// of the clock map (stamped at the previous frame's time).
    pub frames_held_back: u64,
    /// Pongs that answered no ping in flight (ignored).
    pub pongs_unmatched: u64,
    /// Pongs whose round trip was out of bounds (ignored).
    pub pongs_out_of_bounds: u64,
    /// Edge reboots seen (each restarted the clock map).
    pub reboots: u64,
    /// Reconnections at another path than the one lost (`--port auto`).
    pub rediscoveries: u64,
}

/// Everything the link knows, behind one lock.
#[derive(Debug)]
pub struct LinkState {
    /// The recent frames, stamped in host time.
    pub ring: FrameRing,
    /// Edge→host clock mapping.
    pub clock: ClockMap,
    /// The edge's hello.
    pub hello: Option<Hello>,
    /// The newest heartbeat.
    pub heartbeat: Option<Heartbeat>,
    /// Session counters (framing, sequence, onsets).
    pub counters: SessionCounters,
    /// Link statistics.
    pub stats: LinkStats,
    /// Whether the device is open now.
    pub connected: bool,
    /// The protocol version of an edge we refuse to talk to; the link stopped.
    pub version_mismatch: Option<u8>,
    /// The device path in use (it changes when `--port auto` finds the board elsewhere).
    pub port: String,
    /// A reboot was detected from the edge's clock: the sequence restart that follows is the
    /// same reboot.
    reboot_seen_by_clock: bool,
}

impl LinkState {
    fn new(ring_frames: usize, port: String) -> Self {
        Self {
            ring: FrameRing::new(ring_frames),
            clock: ClockMap::new(),
            hello: None,
            heartbeat: None,
            counters: SessionCounters::default(),
            stats: LinkStats::default(),
            connected: false,
            version_mismatch: None,
            port,
            reboot_seen_by_clock: false,
        }
    }

    /// The clock mapping, if any pong has arrived.
    pub fn clock_estimate(&self) -> Option<ClockEstimate> {
        self.clock.estimate()
    }
}

/// A running edge link: a background thread reads the device and keeps [`LinkState`].
pub struct EdgeLink {
    state: Arc<Mutex<LinkState>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

type Port = Box<dyn serialport::SerialPort>;

impl EdgeLink {
    /// Opens the device, waits for its hello and starts the reader thread. Later unplugs are
    /// handled by reconnecting; only this first connection must succeed.
    pub fn open(options: LinkOptions) -> Result<Self, LinkError> {
        let state = Arc::new(Mutex::new(LinkState::new(
            options.ring_frames,
            options.port.clone(),
        )));
        let mut reader = Reader::new(options, state.clone());
        reader.connect()?;
        let stop = Arc::new(AtomicBool::new(false));
        let stop_flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("edge-link".into())
            .spawn(move || reader.run(&stop_flag))
            .map_err(|e| LinkError::Open {
                port: "thread".into(),
                reason: e.to_string(),
            })?;
        Ok(Self {
            state,
            stop,
            thread: Some(thread),
        })
    }

    /// The link's state (hold the guard briefly: the reader thread waits on it).
    pub fn state(&self) -> MutexGuard<'_, LinkState> {
        self.state
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Stops the reader thread.
    pub fn close(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

impl Drop for EdgeLink {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// The reader thread's own state.
struct Reader {
    options: LinkOptions,
    state: Arc<Mutex<LinkState>>,
    session: EdgeSession,
    port: Option<Port>,
    /// The path `port` is (or was last) open at.
    path: String,
    pings: PingTracker,
    next_ping_id: u32,
    next_ping: Instant,
}

impl Reader {
    fn new(options: LinkOptions, state: Arc<Mutex<LinkState>>) -> Self {
        Self {
            path: options.port.clone(),
            options,
            state,
            session: EdgeSession::new(),
            port: None,
            pings: PingTracker::new(),
            next_ping_id: 0,
            next_ping: Instant::now(),
        }
    }

    fn lock(&self) -> MutexGuard<'_, LinkState> {
        self.state
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn open_port(path: &str) -> Result<Port, LinkError> {
        serialport::new(path, 115_200)
            .timeout(Duration::from_millis(5))
            .open()
            .map_err(|e| LinkError::Open {
                port: path.to_owned(),
                reason: e.to_string(),
            })
    }

    /// Connects at the current path, or, with discovery and once the board is known, at a
    /// candidate that answers as the same board.
    fn connect(&mut self) -> Result<(), LinkError> {
        let err = match self.connect_at_path() {
            Ok(()) => return Ok(()),
            Err(e @ LinkError::Version { .. }) => return Err(e),
            Err(e) => e,
        };
        let Some(discovery) = self.options.discovery.clone() else {
            return Err(err);
        };
        let Some(board) = self.lock().hello.as_ref().map(|h| h.board.to_string()) else {
            return Err(err);
        };
        let Ok(candidates) = discovery.candidates() else {
            return Err(err);
        };
        for candidate in candidates {
            let other_board = matches!((&candidate.serial, &self.options.serial),
                (Some(a), Some(b)) if a != b);
            if candidate.path == self.path || other_board {
                continue;
            }
            match self.probe(&candidate.path, &board) {
                Ok((port, bytes)) => {
                    tracing::info!(old = %self.path, new = %candidate.path, "edge found again under another name");
                    self.path = candidate.path;
                    self.port = Some(port);
                    self.session.resync();
                    self.absorb(&bytes);
                    let mut state = self.lock();
                    state.port = self.path.clone();
                    state.stats.rediscoveries += 1;
                    state.connected = true;
                    return Ok(());
                }
                Err(e @ LinkError::Version { .. }) => return Err(e),
                Err(e) => tracing::debug!("not the edge: {e}"),
            }
        }
        Err(err)
    }

    /// Opens `path` and reads it with a session of its own until a hello says which board it
    /// is: ours (its port and every byte read are returned) or not (an error; nothing of it
    /// reached the link's state).
    fn probe(&mut self, path: &str, board: &str) -> Result<(Port, Vec<u8>), LinkError> {
        let mut port = Self::open_port(path)?;
        let mut probe = EdgeSession::new();
        let mut bytes = Vec::new();
        let deadline = Instant::now() + self.options.hello_timeout;
        let mut next_request = Instant::now();
        let mut buf = [0u8; 4096];
        while Instant::now() < deadline {
            if Instant::now() >= next_request {
                for msg in [HostMsg::RequestHello, HostMsg::StartStreaming] {
                    write_msg(&mut port, &msg)?;
                }
                next_request = Instant::now() + HELLO_REPEAT;
            }
            let n = match port.read(&mut buf) {
                Ok(n) => n,
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => 0,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => 0,
                Err(e) => {
                    return Err(LinkError::Open {
                        port: path.to_owned(),
                        reason: e.to_string(),
                    })
                }
            };
            bytes.extend_from_slice(&buf[..n]);
            let mut hello = None;
            probe.feed(&buf[..n], |e| {
                if let EdgeEvent::Hello(h) = e {
                    hello = Some(h);
                }
            });
            match hello {
                Some(h) if h.protocol_version != PROTOCOL_VERSION => {
                    return Err(LinkError::Version {
                        edge: h.protocol_version,
                        host: PROTOCOL_VERSION,
                    })
                }
                Some(h) if h.board.as_str() == board => return Ok((port, bytes)),
                Some(h) => {
                    return Err(LinkError::Identity {
                        port: path.to_owned(),
                        board: h.board.to_string(),
                        want: board.to_owned(),
                    })
                }
                None => {}
            }
        }
        Err(LinkError::NoHello {
            port: path.to_owned(),
            seconds: self.options.hello_timeout.as_secs_f64(),
        })
    }

    /// Opens the current path, asks for a hello and streaming, and waits for the hello.
    fn connect_at_path(&mut self) -> Result<(), LinkError> {
        let port = Self::open_port(&self.path)?;
        self.port = Some(port);
        self.session.resync();
        let deadline = Instant::now() + self.options.hello_timeout;
        let had_hello = self.lock().hello.is_some();
        let mut next_request = Instant::now();
        while Instant::now() < deadline {
            // Both commands are idempotent: repeat them until the edge answers, so one that a
            // noisy line corrupted costs a repeat period, not the whole hello timeout.
            if Instant::now() >= next_request {
                self.send(&HostMsg::RequestHello)?;
                self.send(&HostMsg::StartStreaming)?;
                next_request = Instant::now() + HELLO_REPEAT;
            }
            // After a reconnect, frames alone prove the edge is back.
            let got = self.read_once();
            let state = self.lock();
            if let Some(edge) = state.version_mismatch {
                return Err(LinkError::Version {
                    edge,
                    host: PROTOCOL_VERSION,
                });
            }
            if (!had_hello && state.hello.is_some()) || (had_hello && got > 0) {
                drop(state);
                self.lock().connected = true;
                return Ok(());
            }
        }
        self.port = None;
        Err(LinkError::NoHello {
            port: self.path.clone(),
            seconds: self.options.hello_timeout.as_secs_f64(),
        })
    }

    fn run(&mut self, stop: &AtomicBool) {
        let mut backoff = Duration::from_millis(20);
        while !stop.load(Ordering::Relaxed) {
            if self.port.is_none() {
                match self.connect() {
                    Ok(()) => {
                        backoff = Duration::from_millis(20);
                        self.note_reconnect();
                    }
                    Err(LinkError::Version { .. }) => return,
                    Err(_) => {
                        std::thread::sleep(backoff);
                        backoff = (backoff * 2).min(self.options.max_backoff);
                    }
                }
                continue;
            }
            self.read_once();
            self.ping_if_due();
        }
    }

    /// One read with a short timeout; returns frames received. A read error means the
    /// device went away.
    fn read_once(&mut self) -> usize {
        let mut buf = [0u8; 4096];
        let Some(port) = self.port.as_mut() else {
            return 0;
        };
        let n = match port.read(&mut buf) {
            Ok(0) => return 0,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => return 0,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => return 0,
            Err(_) => {
                self.disconnected();
                return 0;
            }
        };
        self.absorb(&buf[..n])
    }

    /// Decodes bytes just read into the state; returns frames received.
    fn absorb(&mut self, bytes: &[u8]) -> usize {
        let t_rx = host_time::now_us();
        let mut events = Vec::new();
        self.session.feed(bytes, |e| events.push(e));
        let counters = self.session.counters();
        let mut frames = 0;
        let mut restart_streaming = false;
        {
            let state = &mut *self
                .state
                .lock()
                .unwrap_or_else(|poisoned| poisoned.into_inner());
            for event in events {
                let applied = apply(state, &mut self.pings, event, t_rx);
                frames += usize::from(applied.frame);
                restart_streaming |= applied.rebooted;
            }
            state.counters = counters;
        }
        // The edge streams from boot, but a firmware may not: ask again (it is idempotent).
        if restart_streaming && self.send(&HostMsg::StartStreaming).is_err() {
            self.disconnected();
        }
        frames
    }

    fn ping_if_due(&mut self) {
        if Instant::now() < self.next_ping {
            return;
        }
        self.next_ping = Instant::now() + self.options.ping_interval;
        let ping = Ping {
            id: self.next_ping_id,
            t_host_us: host_time::now_us(),
        };
        self.next_ping_id = self.next_ping_id.wrapping_add(1);
        self.pings.sent(ping.id, ping.t_host_us);
        if self.send(&HostMsg::Ping(ping)).is_err() {
            self.disconnected();
        }
    }

    fn send(&mut self, msg: &HostMsg) -> Result<(), LinkError> {
        let port = self.port.as_mut().ok_or_else(|| {
            LinkError::Write(std::io::Error::from(std::io::ErrorKind::NotConnected))
        })?;
        write_msg(port, msg)
    }

    fn disconnected(&mut self) {
        self.port = None;
        let mut state = self.lock();
        if state.connected {
            state.connected = false;
            state.stats.last_outage_us = Some((host_time::now_us(), 0));
        }
    }

    fn note_reconnect(&mut self) {
        let mut state = self.lock();
        if let Some((down, up)) = state.stats.last_outage_us.as_mut() {
            if *up == 0 {
                *up = host_time::now_us().max(*down);
                let up = *up;
                state.stats.reconnects += 1;
                state.stats.reconnect_times_us.push(up);
            }
        }
    }
}

fn write_msg(port: &mut Port, msg: &HostMsg) -> Result<(), LinkError> {
    // A leading delimiter (an empty frame, which the edge ignores) ends whatever a line
    // glitch left in the edge's receive buffer, so this command is never merged with it.
    let mut buf = [0u8; MAX_WIRE_FRAME + 1];
    let len = 1 + avp_protocol::encode(msg, &mut buf[1..])
        .map_err(|e| LinkError::Write(std::io::Error::new(std::io::ErrorKind::InvalidData, e)))?;
    port.write_all(&buf[..len])
        .and_then(|()| port.flush())
        .map_err(LinkError::Write)
}

/// What one event did.
#[derive(Default)]
struct Applied {
    /// It was a frame.
    frame: bool,
    /// It showed that the edge rebooted.
    rebooted: bool,
}

/// Whether an edge timestamp read at host time `t_rx_us` lies so far behind the clock map
/// that the edge must have rebooted since the map was made.
fn clock_fell_back(state: &LinkState, t_edge_us: u64, t_rx_us: u64) -> bool {
    state
        .clock
        .estimate()
        .is_some_and(|c| t_edge_us.saturating_add(REBOOT_BACKSTEP_US) < c.to_edge_us(t_rx_us))
}

/// The edge rebooted: its clock restarted, so the map of the old one is forgotten.
fn rebooted(state: &mut LinkState, how: &str) {
    state.clock.reset();
    state.stats.reboots += 1;
    tracing::warn!(
        reboots = state.stats.reboots,
        "edge rebooted ({how}): clock map restarted"
    );
}

/// `t_host_us`, or the previous frame's host time if a refit of the clock map put it earlier.
/// Both are at most their frame's arrival, so the bound by arrival still holds.
fn monotone_stamp(state: &mut LinkState, t_host_us: u64) -> u64 {
    let previous = state.ring.latest().map_or(0, |f| f.t_host_us);
    if t_host_us < previous {
        // Routine: each pong refits the map, and a refit moves it by a millisecond or two.
        state.stats.frames_held_back += 1;
        tracing::debug!(
            behind_us = previous - t_host_us,
            count = state.stats.frames_held_back,
            "edge frame mapped before the previous one: stamped at the previous one's time"
        );
        return previous;
    }
    t_host_us
}

/// Applies one event to the state.
fn apply(
    state: &mut LinkState,
    pings: &mut PingTracker,
    event: EdgeEvent,
    t_rx_us: u64,
) -> Applied {
    match event {
        EdgeEvent::Hello(hello) => {
            if hello.protocol_version != PROTOCOL_VERSION {
                state.version_mismatch = Some(hello.protocol_version);
            }
            state.hello = Some(hello);
        }
        EdgeEvent::Rebooted => {
            // Seen already if its clock told first (a heartbeat before the first frame).
            if !std::mem::take(&mut state.reboot_seen_by_clock) {
                rebooted(state, "its frame numbering restarted");
            }
            return Applied {
                rebooted: true,
                ..Applied::default()
            };
        }
        EdgeEvent::Frame(frame) => {
            let mut applied = Applied {
                frame: true,
                rebooted: false,
            };
            if clock_fell_back(state, frame.t_edge_us, t_rx_us) {
                rebooted(state, "a frame's clock fell back");
                applied.rebooted = true;
            }
            state.reboot_seen_by_clock = false;
            let mapped = state
                .clock
                .estimate()
                .map_or(t_rx_us, |c| c.to_host_us(frame.t_edge_us));
            if mapped > t_rx_us {
                state.stats.future_frames += 1;
                if state.stats.future_frames.is_power_of_two() {
                    tracing::warn!(
                        seq = frame.seq,
                        ahead_us = mapped - t_rx_us,
                        count = state.stats.future_frames,
                        "edge frame stamped after its arrival: stamped at arrival"
                    );
                }
            }
            let t_host_us = monotone_stamp(state, mapped.min(t_rx_us));
            state.ring.push(TimedFrame {
                t_host_us,
                t_rx_us,
                frame,
            });
            state.stats.frames += 1;
            state.stats.last_frame_host_us = Some(t_rx_us);
            return applied;
        }
        EdgeEvent::Heartbeat(hb) => {
            if clock_fell_back(state, hb.t_edge_us, t_rx_us) {
                rebooted(state, "a heartbeat's clock fell back");
                state.reboot_seen_by_clock = true;
                state.heartbeat = Some(hb);
                return Applied {
                    rebooted: true,
                    ..Applied::default()
                };
            }
            state.heartbeat = Some(hb);
        }
        EdgeEvent::Pong(pong) => match pings.answer(&pong, t_rx_us) {
            Ok((offset, rtt)) => {
                let mut applied = Applied::default();
                if clock_fell_back(state, pong.t_edge_tx_us, t_rx_us) {
                    rebooted(state, "a pong's clock fell back");
                    state.reboot_seen_by_clock = true;
                    applied.rebooted = true;
                }
                tracing::debug!(id = pong.id, offset, rtt, "pong");
                state.clock.add(t_rx_us, offset, rtt);
                return applied;
            }
            Err(e @ PongRejected::Unmatched(_)) => {
                state.stats.pongs_unmatched += 1;
                tracing::debug!("{e}: ignored");
            }
            Err(e @ PongRejected::RoundTrip { .. }) => {
                state.stats.pongs_out_of_bounds += 1;
                tracing::debug!("{e}: ignored");
            }
        },
        EdgeEvent::ConfigAck(_) => {}
        EdgeEvent::Rejected(avp_protocol::FrameError::UnknownVersion(v)) => {
            state.version_mismatch = Some(v);
        }
        EdgeEvent::Rejected(_) => {}
    }
    Applied::default()
}

/// `--port auto`: the one attached avp board, by USB vendor and product id.
pub fn find_board() -> Result<String, LinkError> {
    Discovery::Usb.find_one().map(|c| c.path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use avp_protocol::N_MELS;

    fn frame(seq: u32, t_edge_us: u64) -> EdgeEvent {
        EdgeEvent::Frame(super::super::session::FrameRecord {
            seq,
            t_edge_us,
            mel_q: [0; N_MELS],
            mel_db: [0.0; N_MELS],
            onset_strength: 0.0,
            onset_us: None,
            dsp_epoch: 0,
        })
    }

    #[test]
    fn a_clock_refit_that_moves_the_map_back_never_steps_frame_times_back() {
        let mut state = LinkState::new(100, "pty".into());
        let mut pings = PingTracker::default();
        // Edge clock 1 s ahead of the host's.
        state.clock.add(1_000_000, 1_000_000, 100);
        apply(&mut state, &mut pings, frame(0, 2_000_000), 1_001_000);
        apply(&mut state, &mut pings, frame(1, 2_010_000), 1_011_000);
        // A refit now says the edge is 50 ms further ahead: the next frame would map 40 ms
        // before the one already stamped.
        state.clock.add(1_011_000, 1_050_000, 50);
        apply(&mut state, &mut pings, frame(2, 2_020_000), 1_021_000);
        apply(&mut state, &mut pings, frame(3, 2_100_000), 1_101_000);
        let times: Vec<u64> = (0..4)
            .map(|i| state.ring.window_until(u64::MAX, 4)[i].t_host_us)
            .collect();
        assert!(times.windows(2).all(|w| w[0] <= w[1]), "{times:?}");
        assert_eq!(state.stats.frames_held_back, 1, "{times:?}");
        assert!(state
            .ring
            .window_until(u64::MAX, 4)
            .iter()
            .all(|f| f.t_host_us <= f.t_rx_us));
    }
}
