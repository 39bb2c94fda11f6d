//! The edge link over a serial device (the XIAO's USB CDC-ACM port, or the bench's pty):
//! handshake, background reading, clock pings, and reconnection after an unplug.

use super::clock::{ClockEstimate, ClockMap};
use super::ring::{FrameRing, TimedFrame};
use super::session::{EdgeEvent, EdgeSession, SessionCounters};
use avp_protocol::edge_link::{Heartbeat, Hello, HostMsg, Ping, MAX_WIRE_FRAME};
use avp_protocol::host_time;
use avp_protocol::PROTOCOL_VERSION;
use std::io::{Read, Write};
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
        }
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
}

impl LinkState {
    fn new(ring_frames: usize) -> Self {
        Self {
            ring: FrameRing::new(ring_frames),
            clock: ClockMap::new(),
            hello: None,
            heartbeat: None,
            counters: SessionCounters::default(),
            stats: LinkStats::default(),
            connected: false,
            version_mismatch: None,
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
        let state = Arc::new(Mutex::new(LinkState::new(options.ring_frames)));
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
    next_ping_id: u32,
    next_ping: Instant,
}

impl Reader {
    fn new(options: LinkOptions, state: Arc<Mutex<LinkState>>) -> Self {
        Self {
            options,
            state,
            session: EdgeSession::new(),
            port: None,
            next_ping_id: 0,
            next_ping: Instant::now(),
        }
    }

    fn lock(&self) -> MutexGuard<'_, LinkState> {
        self.state
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Opens the port, asks for a hello and streaming, and waits for the hello.
    fn connect(&mut self) -> Result<(), LinkError> {
        let port = serialport::new(&self.options.port, 115_200)
            .timeout(Duration::from_millis(5))
            .open()
            .map_err(|e| LinkError::Open {
                port: self.options.port.clone(),
                reason: e.to_string(),
            })?;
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
            port: self.options.port.clone(),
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
        let t_rx = host_time::now_us();
        let mut events = Vec::new();
        self.session.feed(&buf[..n], |e| events.push(e));
        let counters = self.session.counters();
        let mut state = self.lock();
        let mut frames = 0;
        for event in events {
            frames += usize::from(apply(&mut state, event, t_rx));
        }
        state.counters = counters;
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
        if self.send(&HostMsg::Ping(ping)).is_err() {
            self.disconnected();
        }
    }

    fn send(&mut self, msg: &HostMsg) -> Result<(), LinkError> {
        // A leading delimiter (an empty frame, which the edge ignores) ends whatever a line
        // glitch left in the edge's receive buffer, so this command is never merged with it.
        let mut buf = [0u8; MAX_WIRE_FRAME + 1];
        let len = 1 + avp_protocol::encode(msg, &mut buf[1..]).map_err(|e| {
            LinkError::Write(std::io::Error::new(std::io::ErrorKind::InvalidData, e))
        })?;
        let port = self.port.as_mut().ok_or_else(|| {
            LinkError::Write(std::io::Error::from(std::io::ErrorKind::NotConnected))
        })?;
        port.write_all(&buf[..len])
            .and_then(|()| port.flush())
            .map_err(LinkError::Write)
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

/// Applies one event to the state; true for a frame.
fn apply(state: &mut LinkState, event: EdgeEvent, t_rx_us: u64) -> bool {
    match event {
        EdgeEvent::Hello(hello) => {
            if hello.protocol_version != PROTOCOL_VERSION {
                state.version_mismatch = Some(hello.protocol_version);
            }
            state.hello = Some(hello);
        }
        EdgeEvent::Frame(frame) => {
            let t_host_us = state
                .clock
                .estimate()
                .map(|c| c.to_host_us(frame.t_edge_us))
                .unwrap_or(t_rx_us);
            state.ring.push(TimedFrame { t_host_us, frame });
            state.stats.frames += 1;
            state.stats.last_frame_host_us = Some(t_rx_us);
            return true;
        }
        EdgeEvent::Heartbeat(hb) => state.heartbeat = Some(hb),
        EdgeEvent::Pong(pong) => {
            let (offset, rtt) = pong.offset_and_rtt(t_rx_us);
            tracing::debug!(id = pong.id, offset, rtt, "pong");
            state.clock.add(t_rx_us, offset, rtt);
        }
        EdgeEvent::ConfigAck(_) => {}
        EdgeEvent::Rejected(avp_protocol::FrameError::UnknownVersion(v)) => {
            state.version_mismatch = Some(v);
        }
        EdgeEvent::Rejected(_) => {}
    }
    false
}

/// `--port auto`: the one attached avp board, by USB vendor and product id.
pub fn find_board() -> Result<String, LinkError> {
    let ports = serialport::available_ports()
        .map_err(|e| LinkError::Discovery(format!("cannot list serial ports: {e}")))?;
    let boards: Vec<String> = ports
        .into_iter()
        .filter(|p| {
            matches!(&p.port_type, serialport::SerialPortType::UsbPort(usb)
                if usb.vid == USB_VID && usb.pid == USB_PID)
        })
        .map(|p| p.port_name)
        .collect();
    match boards.as_slice() {
        [one] => Ok(one.clone()),
        [] => Err(LinkError::Discovery(format!(
            "no avp edge board found (USB {USB_VID:04x}:{USB_PID:04x}); pass --port DEV"
        ))),
        many => Err(LinkError::Discovery(format!(
            "several avp edge boards found, pick one with --port: {}",
            many.join(", ")
        ))),
    }
}
