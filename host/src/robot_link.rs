//! The host's UDP client to the NUC bridge (`nuc/`, or `avp_emulators::nuc` in the bench).
//!
//! One datagram is one authenticated frame of [`avp_protocol::nuc_link`] (HMAC-SHA256 with a
//! pre-shared key, [`load_key`]). [`RobotLink::connect`] says hello with a fresh nonce, waits
//! for the bridge's answer (its nonce), derives the session key and opens the session with a
//! first `Hold`; from then on a background thread receives [`RobotState`]s into a latest-state
//! slot stamped with the host receive time, refusing states that are not authenticated under
//! the session key and dropping states that arrive late, duplicated or replayed (UDP reorders)
//! by their sequence number, and counting losses. Setpoints are sent from the caller's thread,
//! numbered strictly increasing so the NUC drops reordered or replayed ones too.

use std::io::{self, Read, Write};
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

pub use avp_protocol::nuc_link::auth::Psk;
use avp_protocol::nuc_link::auth::{open, random_bytes, seal, Direction, KeyParseError, MacKey};
use avp_protocol::nuc_link::{
    Hold, HostHello, HostToNuc, Nonce, NucHello, NucToHost, NucVersionMismatch, RobotState,
    Setpoint as WireSetpoint, HOST_TO_NUC_MAX_WIRE, MAX_DATAGRAM, NUC_LINK_VERSION,
};
use avp_protocol::{EncodeError, SeqEvent, SeqTracker};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use crate::motion::{Pose, Setpoint};
use avp_protocol::host_time;

/// How long [`RobotLink::connect`] waits for the bridge's hello by default.
pub const HELLO_TIMEOUT: Duration = Duration::from_secs(2);
/// How often the hello is repeated while waiting (UDP may lose it).
const HELLO_REPEAT: Duration = Duration::from_millis(100);
/// How long the receiver blocks before checking whether to stop.
const RECV_POLL: Duration = Duration::from_millis(20);
/// How often the session-opening `Hold` is repeated until the first state arrives.
const OPEN_REPEAT: Duration = Duration::from_millis(20);

/// Why a key file was refused: one line, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum KeyFileError {
    /// It cannot be read.
    #[error("key file {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: io::Error,
    },
    /// Group or others may access it.
    #[error("key file {} is accessible by group or others (mode {mode:04o}); chmod 600 {}", path.display(), path.display())]
    Mode {
        /// The file.
        path: PathBuf,
        /// Its permission bits.
        mode: u32,
    },
    /// Its text is not a key.
    #[error("key file {}: {source}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// Why.
        source: KeyParseError,
    },
}

/// Reads the NUC link's pre-shared key: 64 hex digits, in a file that neither group nor others
/// may access (like an SSH private key; `chmod 600`).
pub fn load_key(path: &Path) -> Result<Psk, KeyFileError> {
    use std::os::unix::fs::PermissionsExt;
    let io = |source| KeyFileError::Io {
        path: path.to_owned(),
        source,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    let mode = file.metadata().map_err(io)?.permissions().mode() & 0o7777;
    if mode & 0o077 != 0 {
        return Err(KeyFileError::Mode {
            path: path.to_owned(),
            mode,
        });
    }
    let mut text = String::new();
    file.take(4096).read_to_string(&mut text).map_err(io)?;
    Psk::parse_hex(&text).map_err(|source| KeyFileError::Parse {
        path: path.to_owned(),
        source,
    })
}

/// Writes a fresh random key to a new file `path` with mode 0600 (refusing to overwrite one)
/// and returns it: what `openssl rand -hex 32 > nuc.key; chmod 600 nuc.key` does.
pub fn write_key_file(path: &Path) -> io::Result<Psk> {
    use std::os::unix::fs::OpenOptionsExt;
    let key: [u8; 32] = random_bytes()?;
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(path)?;
    let hex: String = key.iter().map(|b| format!("{b:02x}")).collect();
    writeln!(file, "{hex}")?;
    file.sync_all()?;
    Ok(Psk::from_bytes(key))
}

/// Why the link failed.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// A socket operation failed.
    #[error("robot link socket: {0}")]
    Io(#[from] io::Error),
    /// The address did not resolve.
    #[error("cannot resolve NUC address {0}")]
    Resolve(String),
    /// The bridge did not answer the hello.
    #[error("no answer from the NUC bridge at {addr} within {waited:?}; is `nuc/avp_nuc_bridge.py` running?")]
    NoHello {
        /// Where we sent it.
        addr: SocketAddr,
        /// How long we waited.
        waited: Duration,
    },
    /// The bridge speaks another protocol version.
    #[error(transparent)]
    Version(#[from] NucVersionMismatch),
    /// The bridge answered the hello but no state came under the session key.
    #[error("the NUC bridge at {addr} answered but sent no state within {waited:?}; do both sides use the same key file?")]
    NoSession {
        /// Where we sent it.
        addr: SocketAddr,
        /// How long we waited.
        waited: Duration,
    },
    /// A session carries at most `u32::MAX` commands (49 days at 1 kHz); reconnect.
    #[error("the NUC session ran out of command numbers; reconnect")]
    SeqExhausted,
    /// A message could not be encoded (never for valid setpoints).
    #[error("cannot encode message: {0}")]
    Encode(#[from] EncodeError),
}

/// A state as received: what the NUC sent and when it arrived.
#[derive(Debug, Clone, PartialEq)]
pub struct ReceivedState {
    /// The message.
    pub state: RobotState,
    /// Host time of arrival, µs ([`host_time::now_us`]).
    pub t_host_rx_us: u64,
}

impl ReceivedState {
    /// The measured pose and closure, if the message's numbers make one.
    pub fn pose(&self) -> Option<Pose> {
        measured_pose(&self.state)
    }
}

/// What the link has seen. Totals since [`RobotLink::connect`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkCounters {
    /// States that decoded.
    pub states_received: u64,
    /// States missing from the sequence when a later one arrived.
    pub states_lost: u64,
    /// States dropped because a newer one had already arrived (reordered or duplicated).
    pub states_late: u64,
    /// Times the bridge's numbering restarted (bridge restart).
    pub restarts: u64,
    /// States refused as older than the newest of the session although the loss tracker read
    /// them as a restart (a replay, or a datagram delayed by more than 16 states).
    pub states_replayed: u64,
    /// Datagrams that did not decode.
    pub decode_errors: u64,
    /// Datagrams refused because their MAC did not verify (no key, another key, another
    /// session).
    pub bad_mac: u64,
    /// Hellos that did not answer ours (another nonce: late or replayed).
    pub hellos_ignored: u64,
    /// Sessions opened after the first (re-hellos answered).
    pub sessions_reopened: u64,
    /// Receive errors from the socket (e.g. ICMP port unreachable while the bridge is down).
    pub recv_errors: u64,
    /// Commands sent.
    pub commands_sent: u64,
    /// Commands whose send failed.
    pub send_errors: u64,
}

/// The session's keys and command counter, shared by the caller's and the receiver's threads.
struct Session {
    key: MacKey,
    seq: u32,
    host_nonce: Nonce,
    /// The nonce of a re-hello waiting for its answer.
    rehello: Option<Nonce>,
    /// A new session whose states have not started yet: the receiver resets its tracking.
    fresh: bool,
}

struct Shared {
    latest: Mutex<Option<ReceivedState>>,
    hello: Mutex<Option<NucHello>>,
    counters: Mutex<LinkCounters>,
    session: Mutex<Session>,
    stop: AtomicBool,
}

/// A poisoned lock only means another thread panicked mid-update of plain data; the data is
/// still the best we have, so keep going rather than take the control loop down.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The UDP client. Dropping it says goodbye (the NUC holds) and stops the receiver.
pub struct RobotLink {
    socket: Arc<UdpSocket>,
    shared: Arc<Shared>,
    receiver: Option<JoinHandle<()>>,
    peer: SocketAddr,
    hello: NucHello,
    hello_key: MacKey,
}

impl RobotLink {
    /// Connects to the bridge at `addr` (e.g. `"172.16.0.2:47800"`) with the pre-shared
    /// key, waiting up to [`HELLO_TIMEOUT`] for its hello and first state.
    pub fn connect(
        addr: impl ToSocketAddrs + std::fmt::Debug,
        key: &Psk,
    ) -> Result<Self, LinkError> {
        Self::connect_timeout(addr, key, HELLO_TIMEOUT)
    }

    /// [`Self::connect`] with an explicit wait.
    pub fn connect_timeout(
        addr: impl ToSocketAddrs + std::fmt::Debug,
        key: &Psk,
        timeout: Duration,
    ) -> Result<Self, LinkError> {
        let name = format!("{addr:?}");
        let peer = addr
            .to_socket_addrs()?
            .next()
            .ok_or(LinkError::Resolve(name))?;
        let bind: SocketAddr = if peer.is_ipv4() {
            "0.0.0.0:0"
        } else {
            "[::]:0"
        }
        .parse()
        .expect("literal address");
        let socket = UdpSocket::bind(bind)?;
        // A connected UDP socket only receives from the peer: stray traffic never reaches us.
        socket.connect(peer)?;
        let start = Instant::now();
        let hello_key = key.hello_key();
        let host_nonce: Nonce = random_bytes()?;
        let hello = await_hello(&socket, peer, &hello_key, host_nonce, timeout)?;
        hello.check_version()?;
        socket.set_read_timeout(Some(RECV_POLL))?;
        let socket = Arc::new(socket);
        let shared = Arc::new(Shared {
            latest: Mutex::new(None),
            hello: Mutex::new(Some(hello.clone())),
            counters: Mutex::new(LinkCounters::default()),
            session: Mutex::new(Session {
                key: key.session_key(&host_nonce, &hello.nuc_nonce),
                seq: 0,
                host_nonce,
                rehello: None,
                fresh: true,
            }),
            stop: AtomicBool::new(false),
        });
        let receiver = {
            let (socket, shared) = (Arc::clone(&socket), Arc::clone(&shared));
            let (key, hello_key) = (key.clone(), hello_key.clone());
            std::thread::Builder::new()
                .name("robot-link-rx".into())
                .spawn(move || receive_loop(&socket, &shared, &key, &hello_key))?
        };
        let mut link = Self {
            socket,
            shared,
            receiver: Some(receiver),
            peer,
            hello,
            hello_key,
        };
        // Open the session: the NUC starts it at the first command under the session key.
        while link.latest().is_none() {
            if start.elapsed() >= timeout {
                return Err(LinkError::NoSession {
                    addr: peer,
                    waited: start.elapsed(),
                });
            }
            link.send_hold()?;
            link.wait_for_state(None, OPEN_REPEAT);
        }
        Ok(link)
    }

    /// Offers the bridge a new session (after a silence: the bridge may have restarted and
    /// lost ours). The receiver opens it when the answer comes; until then commands go on
    /// under the current session.
    pub fn rehello(&self) -> Result<(), LinkError> {
        let nonce: Nonce = random_bytes()?;
        lock(&self.shared.session).rehello = Some(nonce);
        let mut out = [0u8; HOST_TO_NUC_MAX_WIRE];
        let n = seal(
            &host_hello(nonce),
            Direction::HostToNuc,
            &self.hello_key,
            &mut out,
        )?;
        let _ = self.socket.send(&out[..n]);
        Ok(())
    }

    /// The bridge's hello (the first one; [`Self::current_hello`] after a re-hello).
    pub fn nuc_hello(&self) -> &NucHello {
        &self.hello
    }

    /// The bridge's latest hello.
    pub fn current_hello(&self) -> NucHello {
        lock(&self.shared.hello)
            .clone()
            .unwrap_or_else(|| self.hello.clone())
    }

    /// The bridge's address.
    pub fn peer(&self) -> SocketAddr {
        self.peer
    }

    /// Sends a setpoint; returns its sequence number.
    pub fn send_setpoint(&mut self, setpoint: &Setpoint) -> Result<u32, LinkError> {
        self.send_command(|seq| HostToNuc::Setpoint(wire_setpoint(seq, setpoint)))
    }

    /// Asks the NUC to hold its current commanded pose.
    pub fn send_hold(&mut self) -> Result<u32, LinkError> {
        self.send_command(|seq| {
            HostToNuc::Hold(Hold {
                seq,
                t_host_us: host_time::now_us(),
            })
        })
    }

    /// Asks the NUC to clear a reflex and hold where the arm is.
    pub fn send_recover(&mut self) -> Result<u32, LinkError> {
        self.send_command(|seq| {
            HostToNuc::Recover(Hold {
                seq,
                t_host_us: host_time::now_us(),
            })
        })
    }

    /// Numbers, seals and sends one command; returns its number.
    fn send_command(&self, msg: impl FnOnce(u32) -> HostToNuc) -> Result<u32, LinkError> {
        let mut buf = [0u8; HOST_TO_NUC_MAX_WIRE];
        let (seq, n) = {
            let mut s = lock(&self.shared.session);
            // Starts at 1: 0 reads as "no command yet" in RobotState::last_command_seq.
            s.seq = s.seq.checked_add(1).ok_or(LinkError::SeqExhausted)?;
            let n = seal(&msg(s.seq), Direction::HostToNuc, &s.key, &mut buf)?;
            (s.seq, n)
        };
        send_counted(&self.socket, &self.shared, &buf[..n])?;
        Ok(seq)
    }

    /// The newest state received, if any.
    pub fn latest(&self) -> Option<ReceivedState> {
        lock(&self.shared.latest).clone()
    }

    /// Age of the newest state at host time `now_us` (`None` before the first): what the
    /// robot-state watchdog checks.
    pub fn state_age(&self, now_us: u64) -> Option<Duration> {
        lock(&self.shared.latest)
            .as_ref()
            .map(|s| Duration::from_micros(now_us.saturating_sub(s.t_host_rx_us)))
    }

    /// Counters so far.
    pub fn counters(&self) -> LinkCounters {
        *lock(&self.shared.counters)
    }

    /// Waits up to `timeout` for a state newer than sequence number `after` (`None`: any).
    pub fn wait_for_state(&self, after: Option<u32>, timeout: Duration) -> Option<ReceivedState> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self
                .latest()
                .filter(|s| after.is_none_or(|a| s.state.seq != a))
            {
                return Some(s);
            }
            if Instant::now() >= deadline {
                return None;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }
}

fn send_counted(socket: &UdpSocket, shared: &Shared, datagram: &[u8]) -> Result<(), LinkError> {
    let result = socket.send(datagram);
    let mut c = lock(&shared.counters);
    match result {
        Ok(_) => {
            c.commands_sent += 1;
            Ok(())
        }
        Err(e) => {
            c.send_errors += 1;
            Err(e.into())
        }
    }
}

fn host_hello(host_nonce: Nonce) -> HostToNuc {
    HostToNuc::Hello(HostHello {
        protocol_version: NUC_LINK_VERSION,
        t_host_us: host_time::now_us(),
        host_nonce,
    })
}

impl Drop for RobotLink {
    fn drop(&mut self) {
        let _ = self.send_command(|seq| {
            HostToNuc::Bye(Hold {
                seq,
                t_host_us: host_time::now_us(),
            })
        });
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.receiver.take() {
            let _ = t.join();
        }
    }
}

/// The wire form of a smoother setpoint with sequence number `seq`.
pub fn wire_setpoint(seq: u32, sp: &Setpoint) -> WireSetpoint {
    let f = |v: &Vector3<f64>| [v.x as f32, v.y as f32, v.z as f32];
    let q = sp.pose.orientation.quaternion();
    WireSetpoint {
        seq,
        t_host_us: sp.t.as_us(),
        position: f(&sp.pose.position),
        orientation: [q.i as f32, q.j as f32, q.k as f32, q.w as f32],
        linear_velocity: f(&sp.velocity.linear),
        angular_velocity: f(&sp.velocity.angular),
        gripper: sp.pose.closure.clamp(0.0, 1.0) as f32,
    }
}

/// The pose and closure of a robot state, if its numbers make one (finite, quaternion not
/// near zero; it is renormalised).
pub fn measured_pose(s: &RobotState) -> Option<Pose> {
    let p = s.position.map(f64::from);
    let [x, y, z, w] = s.orientation.map(f64::from);
    let q = Quaternion::new(w, x, y, z);
    let finite = p.iter().chain(q.coords.iter()).all(|v| v.is_finite()) && s.gripper.is_finite();
    if !finite || q.norm() < 0.5 {
        return None;
    }
    Some(Pose::new(
        Vector3::from(p),
        UnitQuaternion::from_quaternion(q),
        f64::from(s.gripper).clamp(0.0, 1.0),
    ))
}

fn await_hello(
    socket: &UdpSocket,
    peer: SocketAddr,
    hello_key: &MacKey,
    host_nonce: Nonce,
    timeout: Duration,
) -> Result<NucHello, LinkError> {
    let start = Instant::now();
    let mut buf = [0u8; MAX_DATAGRAM + 1];
    let mut out = [0u8; HOST_TO_NUC_MAX_WIRE];
    while start.elapsed() < timeout {
        let n = seal(
            &host_hello(host_nonce),
            Direction::HostToNuc,
            hello_key,
            &mut out,
        )?;
        // A send can fail while the peer's port is closed (ICMP unreachable): keep trying.
        let _ = socket.send(&out[..n]);
        let repeat_at = Instant::now() + HELLO_REPEAT;
        while Instant::now() < repeat_at {
            socket.set_read_timeout(Some(
                repeat_at
                    .saturating_duration_since(Instant::now())
                    .max(Duration::from_millis(1)),
            ))?;
            let len = match socket.recv(&mut buf) {
                Ok(len) => len,
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                    ) =>
                {
                    continue
                }
                Err(_) => {
                    std::thread::sleep(Duration::from_millis(5));
                    continue;
                }
            };
            if let Some(h) = verified_hello(&mut buf[..len], hello_key) {
                if h.host_nonce == host_nonce {
                    return Ok(h);
                }
            }
        }
    }
    Err(LinkError::NoHello {
        addr: peer,
        waited: start.elapsed(),
    })
}

/// A NUC hello authenticated with the hello key, if `datagram` is one.
fn verified_hello(datagram: &mut [u8], hello_key: &MacKey) -> Option<NucHello> {
    let opened = open(datagram).ok()?;
    if !opened.is_hello() {
        return None;
    }
    match opened
        .verify(hello_key, Direction::NucToHost)
        .ok()?
        .decode()
    {
        Ok(NucToHost::Hello(h)) => Some(h),
        _ => None,
    }
}

fn receive_loop(socket: &UdpSocket, shared: &Shared, psk: &Psk, hello_key: &MacKey) {
    let mut tracker = SeqTracker::new();
    let mut newest: Option<u32> = None;
    let mut buf = [0u8; MAX_DATAGRAM + 1];
    while !shared.stop.load(Ordering::SeqCst) {
        let len = match socket.recv(&mut buf) {
            Ok(len) => len,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                continue
            }
            Err(_) => {
                lock(&shared.counters).recv_errors += 1;
                // Errors such as ECONNREFUSED repeat at once: do not spin on them.
                std::thread::sleep(Duration::from_millis(1));
                continue;
            }
        };
        let t_host_rx_us = host_time::now_us();
        let Ok(opened) = open(&mut buf[..len]) else {
            lock(&shared.counters).decode_errors += 1;
            continue;
        };
        if opened.is_hello() {
            let Ok(verified) = opened.verify(hello_key, Direction::NucToHost) else {
                lock(&shared.counters).bad_mac += 1;
                continue;
            };
            match verified.decode::<NucToHost>() {
                Ok(NucToHost::Hello(h)) => on_rehello(socket, shared, psk, h),
                _ => lock(&shared.counters).decode_errors += 1,
            }
            continue;
        }
        let verified = {
            let mut s = lock(&shared.session);
            if std::mem::take(&mut s.fresh) {
                // A new session: its states are numbered afresh.
                tracker.reset();
                newest = None;
            }
            opened.verify(&s.key, Direction::NucToHost)
        };
        let Ok(verified) = verified else {
            lock(&shared.counters).bad_mac += 1;
            continue;
        };
        match verified.decode::<NucToHost>() {
            Ok(NucToHost::State(state)) => {
                on_state(shared, &mut tracker, &mut newest, state, t_host_rx_us)
            }
            _ => lock(&shared.counters).decode_errors += 1,
        }
    }
}

/// The answer to a re-hello: open the new session (the first command under its key does it).
fn on_rehello(socket: &UdpSocket, shared: &Shared, psk: &Psk, hello: NucHello) {
    let datagram = {
        let mut s = lock(&shared.session);
        if s.rehello != Some(hello.host_nonce) || hello.check_version().is_err() {
            drop(s);
            lock(&shared.counters).hellos_ignored += 1;
            return;
        }
        s.rehello = None;
        s.key = psk.session_key(&hello.host_nonce, &hello.nuc_nonce);
        s.host_nonce = hello.host_nonce;
        s.seq = 1;
        s.fresh = true;
        let mut out = [0u8; HOST_TO_NUC_MAX_WIRE];
        let hold = HostToNuc::Hold(Hold {
            seq: 1,
            t_host_us: host_time::now_us(),
        });
        seal(&hold, Direction::HostToNuc, &s.key, &mut out)
            .ok()
            .map(|n| out[..n].to_vec())
    };
    *lock(&shared.hello) = Some(hello);
    lock(&shared.counters).sessions_reopened += 1;
    if let Some(d) = datagram {
        let _ = send_counted(socket, shared, &d);
    }
}

fn on_state(
    shared: &Shared,
    tracker: &mut SeqTracker,
    newest: &mut Option<u32>,
    state: RobotState,
    t_host_rx_us: u64,
) {
    let event = tracker.observe(state.seq);
    // Within a session states only move forward: a late, duplicated or replayed one (which the
    // loss tracker may read as a restart) never replaces a newer one.
    let fresh = event != SeqEvent::Late && newest.is_none_or(|n| state.seq > n);
    {
        let mut c = lock(&shared.counters);
        let seq = tracker.counters();
        c.states_received = seq.received;
        c.states_lost = seq.lost;
        c.states_late = seq.late;
        c.states_replayed += u64::from(!fresh && event != SeqEvent::Late);
        c.restarts = seq.restarts;
    }
    if fresh {
        *newest = Some(state.seq);
        *lock(&shared.latest) = Some(ReceivedState {
            state,
            t_host_rx_us,
        });
    }
}
