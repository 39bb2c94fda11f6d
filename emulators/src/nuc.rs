//! The emulated NUC: the bridge of `nuc/` in software, over real UDP, so the host's
//! `robot_link` and everything above it run unchanged against the bench.
//!
//! It speaks [`avp_protocol::nuc_link`], streams [`RobotState`]s at 1 kHz to whoever said hello,
//! holds by itself after 50 ms without setpoints, and drives any [`RobotModel`] (the simple
//! [`FirstOrderRobot`] here; the simulated world's arm in `avp_hil::realtime::WorldArm`). Link
//! faults (dropped or reordered states, paused streaming) can be injected for the tests.

mod core;
mod model;

pub use self::core::{to_command, NucCore, NucStats, SessionEvent};
pub use self::model::{CommandedPose, FirstOrderRobot, ModelState, RobotModel, READY_Q};

use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use avp_protocol::encode;
use avp_protocol::nuc_link::{
    decode_datagram, ControllerMode, HostToNuc, NucHello, NucToHost, RobotState, MAX_DATAGRAM,
    NUC_TO_HOST_MAX_WIRE, NUC_WATCHDOG_MS, STATE_RATE_HZ,
};

/// Faults injected on the state stream.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkFaults {
    /// Drop every n-th state (0: none). Its number is used, so the host sees a gap.
    pub drop_every: u32,
    /// Send every n-th state after the one that follows it (0: none): the host sees it late.
    pub swap_every: u32,
    /// Send no states at all (the host's robot-state watchdog should fire).
    pub pause: bool,
}

/// How the emulated NUC runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NucConfig {
    /// Where to listen (port 0: any free port).
    pub bind: SocketAddr,
    /// States per second.
    pub state_rate_hz: f64,
    /// No setpoint for this long while tracking → hold.
    pub watchdog: Duration,
    /// Faults at start.
    pub faults: LinkFaults,
}

impl Default for NucConfig {
    /// Loopback, any port, 1 kHz, 50 ms, no faults.
    fn default() -> Self {
        Self {
            bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            state_rate_hz: f64::from(STATE_RATE_HZ),
            watchdog: Duration::from_millis(u64::from(NUC_WATCHDOG_MS)),
            faults: LinkFaults::default(),
        }
    }
}

struct Shared<M> {
    core: Mutex<NucCore<M>>,
    faults: Mutex<LinkFaults>,
    stop: AtomicBool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// A running emulated NUC; stops when dropped.
pub struct EmulatedNuc<M: RobotModel> {
    addr: SocketAddr,
    shared: Arc<Shared<M>>,
    thread: Option<JoinHandle<()>>,
}

impl<M: RobotModel> EmulatedNuc<M> {
    /// Binds and starts the NUC thread around `model`.
    pub fn spawn(config: NucConfig, model: M) -> io::Result<Self> {
        let socket = UdpSocket::bind(config.bind)?;
        let addr = socket.local_addr()?;
        let shared = Arc::new(Shared {
            core: Mutex::new(NucCore::new(model, config.watchdog.as_secs_f64())),
            faults: Mutex::new(config.faults),
            stop: AtomicBool::new(false),
        });
        let thread = {
            let shared = Arc::clone(&shared);
            std::thread::Builder::new()
                .name("emulated-nuc".into())
                .spawn(move || run(&socket, &shared, config.state_rate_hz))?
        };
        Ok(Self {
            addr,
            shared,
            thread: Some(thread),
        })
    }

    /// The address to connect the host's robot link to.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Counters so far.
    pub fn stats(&self) -> NucStats {
        lock(&self.shared.core).stats()
    }

    /// The controller mode now.
    pub fn mode(&self) -> ControllerMode {
        lock(&self.shared.core).mode()
    }

    /// Changes the injected faults.
    pub fn set_faults(&self, faults: LinkFaults) {
        *lock(&self.shared.faults) = faults;
    }

    /// Runs `f` on the model (to read it, or inject a reflex).
    pub fn with_model<R>(&self, f: impl FnOnce(&mut M) -> R) -> R {
        f(lock(&self.shared.core).model_mut())
    }
}

impl<M: RobotModel> Drop for EmulatedNuc<M> {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Per-stream state of the socket layer.
struct Stream {
    peer: Option<SocketAddr>,
    held_back: Option<RobotState>,
}

fn run<M: RobotModel>(socket: &UdpSocket, shared: &Shared<M>, rate_hz: f64) {
    let period = Duration::from_secs_f64(1.0 / rate_hz.clamp(1.0, 10_000.0));
    let start = Instant::now();
    let mut next_tick = start + period;
    let mut stream = Stream {
        peer: None,
        held_back: None,
    };
    let mut buf = [0u8; MAX_DATAGRAM + 1];
    while !shared.stop.load(Ordering::SeqCst) {
        let wait = next_tick.saturating_duration_since(Instant::now());
        if !wait.is_zero() {
            // Block for commands until the next tick: they are applied as they arrive.
            let _ = socket.set_read_timeout(Some(wait.max(Duration::from_micros(50))));
            if let Ok((len, from)) = socket.recv_from(&mut buf) {
                let now = start.elapsed().as_secs_f64();
                on_datagram(socket, shared, &mut stream, &mut buf[..len], from, now);
            }
            continue;
        }
        let now = start.elapsed().as_secs_f64();
        let state = lock(&shared.core).tick(now, period.as_secs_f64());
        send_state(socket, shared, &mut stream, state);
        next_tick += period;
        // After a stall (a descheduled thread), do not burst to catch up.
        if Instant::now() > next_tick + period * 10 {
            next_tick = Instant::now() + period;
        }
    }
}

fn on_datagram<M: RobotModel>(
    socket: &UdpSocket,
    shared: &Shared<M>,
    stream: &mut Stream,
    datagram: &mut [u8],
    from: SocketAddr,
    now: f64,
) {
    let Ok(msg) = decode_datagram::<HostToNuc>(datagram) else {
        lock(&shared.core).stats_mut().decode_errors += 1;
        return;
    };
    // Only the session's host may command (and a hello opens a new session).
    if stream.peer.is_some_and(|p| p != from) && !matches!(msg, HostToNuc::Hello(_)) {
        return;
    }
    let event = lock(&shared.core).handle(&msg, now);
    match event {
        SessionEvent::Hello { t_host_us } => {
            stream.peer = Some(from);
            stream.held_back = None;
            let hello = NucToHost::Hello(NucHello {
                protocol_version: avp_protocol::PROTOCOL_VERSION,
                t_host_us,
                bridge: "hil-emulated".try_into().unwrap_or_default(),
                state_rate_hz: STATE_RATE_HZ,
                watchdog_ms: NUC_WATCHDOG_MS,
            });
            send(socket, from, &hello);
        }
        SessionEvent::Bye => stream.peer = None,
        SessionEvent::None => {}
    }
}

fn send_state<M: RobotModel>(
    socket: &UdpSocket,
    shared: &Shared<M>,
    stream: &mut Stream,
    state: RobotState,
) {
    let Some(peer) = stream.peer else { return };
    let faults = *lock(&shared.faults);
    let n = u64::from(state.seq) + 1;
    let hit = |every: u32| every > 0 && n % u64::from(every) == 0;
    if faults.pause {
        return;
    }
    if hit(faults.drop_every) {
        lock(&shared.core).stats_mut().states_dropped += 1;
        return;
    }
    if hit(faults.swap_every) && stream.held_back.is_none() {
        lock(&shared.core).stats_mut().states_reordered += 1;
        stream.held_back = Some(state);
        return;
    }
    send(socket, peer, &NucToHost::State(state));
    if let Some(late) = stream.held_back.take() {
        send(socket, peer, &NucToHost::State(late));
    }
}

fn send(socket: &UdpSocket, to: SocketAddr, msg: &NucToHost) {
    let mut out = [0u8; NUC_TO_HOST_MAX_WIRE];
    if let Ok(n) = encode(msg, &mut out) {
        // UDP: a failed send is a lost datagram, which the protocol tolerates.
        let _ = socket.send_to(&out[..n], to);
    }
}
