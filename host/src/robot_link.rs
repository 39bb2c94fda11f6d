//! The host's UDP client to the NUC bridge (`nuc/`, or `avp_emulators::nuc` in the bench).
//!
//! One datagram is one frame of [`avp_protocol::nuc_link`]. [`RobotLink::connect`] says hello
//! and waits for the bridge's answer; from then on a background thread receives
//! [`RobotState`]s into a latest-state slot stamped with the host receive time, dropping
//! states that arrive late or duplicated (UDP reorders) by their sequence number and counting
//! losses. Setpoints are sent from the caller's thread, numbered so the NUC drops reordered
//! ones too.

use std::io;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use avp_protocol::nuc_link::{
    decode_datagram, Hold, HostHello, HostToNuc, NucHello, NucToHost, NucVersionMismatch,
    RobotState, Setpoint as WireSetpoint, HOST_TO_NUC_MAX_WIRE, MAX_DATAGRAM,
};
use avp_protocol::{encode, EncodeError, SeqEvent, SeqTracker, PROTOCOL_VERSION};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use crate::motion::{Pose, Setpoint};
use avp_protocol::host_time;

/// How long [`RobotLink::connect`] waits for the bridge's hello by default.
pub const HELLO_TIMEOUT: Duration = Duration::from_secs(2);
/// How often the hello is repeated while waiting (UDP may lose it).
const HELLO_REPEAT: Duration = Duration::from_millis(100);
/// How long the receiver blocks before checking whether to stop.
const RECV_POLL: Duration = Duration::from_millis(20);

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
    pub fn pose(&self) -> Option<(Pose, f64)> {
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
    /// Datagrams that did not decode.
    pub decode_errors: u64,
    /// Receive errors from the socket (e.g. ICMP port unreachable while the bridge is down).
    pub recv_errors: u64,
    /// Commands sent.
    pub commands_sent: u64,
    /// Commands whose send failed.
    pub send_errors: u64,
}

#[derive(Default)]
struct Shared {
    latest: Mutex<Option<ReceivedState>>,
    hello: Mutex<Option<NucHello>>,
    counters: Mutex<LinkCounters>,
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
    seq: u32,
    hello: NucHello,
}

impl RobotLink {
    /// Connects to the bridge at `addr` (e.g. `"172.16.0.2:47800"`), waiting up to
    /// [`HELLO_TIMEOUT`] for its hello.
    pub fn connect(addr: impl ToSocketAddrs + std::fmt::Debug) -> Result<Self, LinkError> {
        Self::connect_timeout(addr, HELLO_TIMEOUT)
    }

    /// [`Self::connect`] with an explicit wait.
    pub fn connect_timeout(
        addr: impl ToSocketAddrs + std::fmt::Debug,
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
        let hello = await_hello(&socket, peer, timeout)?;
        hello.check_version()?;
        socket.set_read_timeout(Some(RECV_POLL))?;
        let socket = Arc::new(socket);
        let shared = Arc::new(Shared::default());
        *lock(&shared.hello) = Some(hello.clone());
        let receiver = {
            let (socket, shared) = (Arc::clone(&socket), Arc::clone(&shared));
            std::thread::Builder::new()
                .name("robot-link-rx".into())
                .spawn(move || receive_loop(&socket, &shared))?
        };
        Ok(Self {
            socket,
            shared,
            receiver: Some(receiver),
            peer,
            seq: 0,
            hello,
        })
    }

    /// The bridge's hello.
    pub fn nuc_hello(&self) -> &NucHello {
        &self.hello
    }

    /// The bridge's address.
    pub fn peer(&self) -> SocketAddr {
        self.peer
    }

    /// Sends a setpoint; returns its sequence number.
    pub fn send_setpoint(&mut self, setpoint: &Setpoint) -> Result<u32, LinkError> {
        let seq = self.next_seq();
        self.send(&HostToNuc::Setpoint(wire_setpoint(seq, setpoint)))?;
        Ok(seq)
    }

    /// Asks the NUC to hold its current commanded pose.
    pub fn send_hold(&mut self) -> Result<u32, LinkError> {
        let seq = self.next_seq();
        self.send(&HostToNuc::Hold(Hold {
            seq,
            t_host_us: host_time::now_us(),
        }))?;
        Ok(seq)
    }

    /// Asks the NUC to clear a reflex and hold where the arm is.
    pub fn send_recover(&mut self) -> Result<u32, LinkError> {
        let seq = self.next_seq();
        self.send(&HostToNuc::Recover(Hold {
            seq,
            t_host_us: host_time::now_us(),
        }))?;
        Ok(seq)
    }

    /// Sends any message as one datagram.
    pub fn send(&mut self, msg: &HostToNuc) -> Result<(), LinkError> {
        let mut buf = [0u8; HOST_TO_NUC_MAX_WIRE];
        let n = encode(msg, &mut buf)?;
        let result = self.socket.send(&buf[..n]);
        let mut c = lock(&self.shared.counters);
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

    fn next_seq(&mut self) -> u32 {
        // Starts at 1: 0 reads as "no command yet" in RobotState::last_command_seq.
        self.seq = self.seq.wrapping_add(1).max(1);
        self.seq
    }
}

impl Drop for RobotLink {
    fn drop(&mut self) {
        let _ = self.send(&HostToNuc::Bye);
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
        gripper: sp.gripper.clamp(0.0, 1.0) as f32,
    }
}

/// The pose and closure of a robot state, if its numbers make one (finite, quaternion not
/// near zero; it is renormalised).
pub fn measured_pose(s: &RobotState) -> Option<(Pose, f64)> {
    let p = s.position.map(f64::from);
    let [x, y, z, w] = s.orientation.map(f64::from);
    let q = Quaternion::new(w, x, y, z);
    let finite = p.iter().chain(q.coords.iter()).all(|v| v.is_finite()) && s.gripper.is_finite();
    if !finite || q.norm() < 0.5 {
        return None;
    }
    Some((
        Pose::new(Vector3::from(p), UnitQuaternion::from_quaternion(q)),
        f64::from(s.gripper).clamp(0.0, 1.0),
    ))
}

fn await_hello(
    socket: &UdpSocket,
    peer: SocketAddr,
    timeout: Duration,
) -> Result<NucHello, LinkError> {
    let start = Instant::now();
    let mut buf = [0u8; MAX_DATAGRAM + 1];
    let mut out = [0u8; HOST_TO_NUC_MAX_WIRE];
    while start.elapsed() < timeout {
        let hello = HostToNuc::Hello(HostHello {
            protocol_version: PROTOCOL_VERSION,
            t_host_us: host_time::now_us(),
        });
        let n = encode(&hello, &mut out)?;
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
            if let Ok(NucToHost::Hello(h)) = decode_datagram::<NucToHost>(&mut buf[..len]) {
                return Ok(h);
            }
        }
    }
    Err(LinkError::NoHello {
        addr: peer,
        waited: start.elapsed(),
    })
}

fn receive_loop(socket: &UdpSocket, shared: &Shared) {
    let mut tracker = SeqTracker::new();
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
        match decode_datagram::<NucToHost>(&mut buf[..len]) {
            Ok(NucToHost::State(state)) => on_state(shared, &mut tracker, state, t_host_rx_us),
            Ok(NucToHost::Hello(hello)) => {
                // The bridge restarted its session (answering a late hello): new numbering.
                tracker.reset();
                *lock(&shared.hello) = Some(hello);
            }
            Err(_) => lock(&shared.counters).decode_errors += 1,
        }
    }
}

fn on_state(shared: &Shared, tracker: &mut SeqTracker, state: RobotState, t_host_rx_us: u64) {
    let event = tracker.observe(state.seq);
    {
        let mut c = lock(&shared.counters);
        let seq = tracker.counters();
        c.states_received = seq.received;
        c.states_lost = seq.lost;
        c.states_late = seq.late;
        c.restarts = seq.restarts;
    }
    if event != SeqEvent::Late {
        *lock(&shared.latest) = Some(ReceivedState {
            state,
            t_host_rx_us,
        });
    }
}
