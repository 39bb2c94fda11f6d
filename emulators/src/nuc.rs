//! The emulated NUC: the bridge of `nuc/` in software, over real UDP, so the host's
//! `robot_link` and everything above it run unchanged against the bench.
//!
//! It speaks [`avp_protocol::nuc_link`] as the bridge does: every datagram authenticated
//! (HMAC-SHA256 with the pre-shared key of [`NucConfig::key`]), a session opened only by a
//! command under the session key of both hellos' nonces, command numbers strictly increasing
//! within it, states at 1 kHz to the session's host, at most [`NucConfig::max_datagrams_per_tick`]
//! datagrams read per tick; it holds by itself after 50 ms without setpoints, refuses steps
//! beyond the Panda's limits or outside its workspace box, and drives any [`RobotModel`] (the
//! simple [`FirstOrderRobot`] here; the simulated world's arm in
//! `avp_hil::loops::realtime::WorldArm`). Link faults (dropped or reordered states, paused streaming)
//! can be injected for the tests.

mod core;
mod model;

pub use self::core::{to_command, NucCore, NucStats, NucWorkspace, SessionEvent};
pub use self::model::{CommandedPose, FirstOrderRobot, ModelState, RobotModel, READY_Q};

use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use avp_protocol::nuc_link::auth::{open, seal, Direction, MacKey, Psk};
use avp_protocol::nuc_link::{
    HostToNuc, Nonce, NucHello, NucToHost, RobotMode, RobotState, MAX_DATAGRAM, NUC_LINK_VERSION,
    NUC_TO_HOST_MAX_WIRE, NUC_WATCHDOG_MS, STATE_RATE_HZ,
};
use avp_protocol::CommandSeq;

/// Datagrams read per tick at most by default: the rest wait in the socket buffer, so the
/// tick (its watchdog, its state) keeps its period under a flood.
pub const MAX_DATAGRAMS_PER_TICK: usize = 64;
/// Hellos answered and not yet confirmed that the NUC remembers.
const PENDING_SESSIONS: usize = 4;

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
#[derive(Debug, Clone)]
pub struct NucConfig {
    /// The pre-shared key (the host's `[robot] key_file`).
    pub key: Psk,
    /// The NUC's own workspace box.
    pub workspace: NucWorkspace,
    /// Datagrams read per tick at most.
    pub max_datagrams_per_tick: usize,
    /// Where to listen (port 0: any free port).
    pub bind: SocketAddr,
    /// States per second.
    pub state_rate_hz: f64,
    /// No setpoint for this long while tracking → hold.
    pub watchdog: Duration,
    /// Faults at start.
    pub faults: LinkFaults,
}

impl NucConfig {
    /// Loopback, any port, 1 kHz, 50 ms, the default workspace, no faults, with `key`.
    pub fn new(key: Psk) -> Self {
        Self {
            key,
            workspace: NucWorkspace::default(),
            max_datagrams_per_tick: MAX_DATAGRAMS_PER_TICK,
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
            core: Mutex::new(
                NucCore::new(model, config.watchdog.as_secs_f64()).with_workspace(config.workspace),
            ),
            faults: Mutex::new(config.faults),
            stop: AtomicBool::new(false),
        });
        let thread = {
            let shared = Arc::clone(&shared);
            std::thread::Builder::new()
                .name("emulated-nuc".into())
                .spawn(move || run(&socket, &shared, &config))?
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
    pub fn mode(&self) -> RobotMode {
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

/// A session offered (hello answered) or open.
struct Session {
    host_nonce: Nonce,
    nuc_nonce: Nonce,
    key: MacKey,
    peer: SocketAddr,
    commands: CommandSeq,
}

/// Per-stream state of the socket layer: the handshake, the session, the state stream.
struct Stream {
    psk: Psk,
    hello_key: MacKey,
    active: Option<Session>,
    pending: Vec<Session>,
    held_back: Option<RobotState>,
}

fn run<M: RobotModel>(socket: &UdpSocket, shared: &Shared<M>, config: &NucConfig) {
    let rate_hz = config.state_rate_hz;
    let period = Duration::from_secs_f64(1.0 / rate_hz.clamp(1.0, 10_000.0));
    let start = Instant::now();
    let mut next_tick = start + period;
    let mut stream = Stream {
        psk: config.key.clone(),
        hello_key: config.key.hello_key(),
        active: None,
        pending: Vec::new(),
        held_back: None,
    };
    let mut buf = [0u8; MAX_DATAGRAM + 1];
    let mut drained = 0;
    while !shared.stop.load(Ordering::SeqCst) {
        let wait = next_tick.saturating_duration_since(Instant::now());
        // Block for commands until the next tick, applied as they arrive, but no more than
        // the bound per tick: under a flood the tick still comes on time.
        if !wait.is_zero() && drained < config.max_datagrams_per_tick {
            let _ = socket.set_read_timeout(Some(wait.max(Duration::from_micros(50))));
            if let Ok((len, from)) = socket.recv_from(&mut buf) {
                drained += 1;
                let now = start.elapsed().as_secs_f64();
                on_datagram(socket, shared, &mut stream, &mut buf[..len], from, now);
            }
            continue;
        }
        if drained >= config.max_datagrams_per_tick {
            lock(&shared.core).stats_mut().ticks_at_drain_limit += 1;
            std::thread::sleep(wait);
        }
        drained = 0;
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
    let mut core = lock(&shared.core);
    core.stats_mut().datagrams += 1;
    let opened = match open(datagram) {
        Ok(o) => o,
        Err(avp_protocol::FrameError::UnknownVersion(_)) => {
            core.stats_mut().wrong_version += 1;
            return;
        }
        Err(_) => {
            core.stats_mut().decode_errors += 1;
            return;
        }
    };
    if opened.is_hello() {
        let hello = opened
            .verify(&stream.hello_key, Direction::HostToNuc)
            .map(|v| v.decode::<HostToNuc>());
        let h = match hello {
            Ok(Ok(HostToNuc::Hello(h))) if h.protocol_version == NUC_LINK_VERSION => h,
            Ok(Ok(_)) => return core.stats_mut().wrong_version += 1,
            Ok(Err(_)) => return core.stats_mut().decode_errors += 1,
            Err(_) => return core.stats_mut().bad_mac += 1,
        };
        drop(core);
        return on_hello(socket, shared, stream, h.host_nonce, h.t_host_us, from);
    }
    // The session's key, or an offer's: the first command under an offer's key opens it.
    let (session, offer) = if let Some(s) = stream
        .active
        .as_mut()
        .filter(|s| opened.verify(&s.key, Direction::HostToNuc).is_ok())
    {
        (s, None)
    } else if let Some(i) = stream
        .pending
        .iter()
        .position(|s| opened.verify(&s.key, Direction::HostToNuc).is_ok())
    {
        (&mut stream.pending[i], Some(i))
    } else {
        let st = core.stats_mut();
        if stream.active.is_some() || !stream.pending.is_empty() {
            st.bad_mac += 1;
        } else {
            st.no_session += 1;
        }
        return;
    };
    let Ok(Ok(msg)) = opened
        .verify(&session.key, Direction::HostToNuc)
        .map(|v| v.decode::<HostToNuc>())
    else {
        return core.stats_mut().decode_errors += 1;
    };
    let seq = match &msg {
        HostToNuc::Setpoint(sp) => sp.seq,
        HostToNuc::Hold(h) | HostToNuc::Recover(h) | HostToNuc::Bye(h) => h.seq,
        HostToNuc::Hello(_) => 0,
    };
    // A session's datagram from another address is a capture replayed (or relayed) by someone
    // else; from the session's address, an old or repeated number is a late duplicate or a
    // replay with a forged source. Each is counted under its own name, never applied.
    if from != session.peer {
        return core.stats_mut().wrong_peer += 1;
    }
    if seq <= session.commands.last() {
        return core.stats_mut().commands_stale += 1;
    }
    session.commands.accept(seq);
    if let Some(i) = offer {
        stream.active = Some(stream.pending.swap_remove(i));
        stream.pending.clear();
        stream.held_back = None;
        core.stats_mut().sessions_opened += 1;
        core.open_session();
    }
    if core.handle(&msg, now) == SessionEvent::Bye {
        stream.active = None;
    }
}

fn on_hello<M: RobotModel>(
    socket: &UdpSocket,
    shared: &Shared<M>,
    stream: &mut Stream,
    host_nonce: Nonce,
    t_host_us: u64,
    from: SocketAddr,
) {
    // The running session's hello again: from its host (late, or repeated) its answer again,
    // nothing else; from anyone else a replayed capture, refused unanswered (no reflection).
    let answer = if let Some(s) = stream
        .active
        .as_ref()
        .filter(|s| s.host_nonce == host_nonce)
    {
        if s.peer != from {
            lock(&shared.core).stats_mut().hello_replays += 1;
            return;
        }
        (s.host_nonce, s.nuc_nonce)
    } else if let Some(s) = stream
        .pending
        .iter()
        .find(|s| s.host_nonce == host_nonce && s.peer == from)
    {
        (s.host_nonce, s.nuc_nonce)
    } else {
        let nuc_nonce: Nonce = match avp_protocol::nuc_link::auth::random_bytes() {
            Ok(n) => n,
            Err(_) => return,
        };
        if stream.pending.len() == PENDING_SESSIONS {
            stream.pending.remove(0);
        }
        stream.pending.push(Session {
            host_nonce,
            nuc_nonce,
            key: stream.psk.session_key(&host_nonce, &nuc_nonce),
            peer: from,
            commands: CommandSeq::new(),
        });
        (host_nonce, nuc_nonce)
    };
    lock(&shared.core).stats_mut().hellos_answered += 1;
    let hello = NucToHost::Hello(NucHello {
        protocol_version: NUC_LINK_VERSION,
        t_host_us,
        host_nonce: answer.0,
        nuc_nonce: answer.1,
        bridge: "hil-emulated".try_into().unwrap_or_default(),
        state_rate_hz: STATE_RATE_HZ,
        watchdog_ms: NUC_WATCHDOG_MS,
    });
    send(socket, from, &stream.hello_key, &hello);
}

fn send_state<M: RobotModel>(
    socket: &UdpSocket,
    shared: &Shared<M>,
    stream: &mut Stream,
    state: RobotState,
) {
    let Some((peer, key)) = stream.active.as_ref().map(|s| (s.peer, s.key.clone())) else {
        return;
    };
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
    send(socket, peer, &key, &NucToHost::State(state));
    if let Some(late) = stream.held_back.take() {
        send(socket, peer, &key, &NucToHost::State(late));
    }
}

fn send(socket: &UdpSocket, to: SocketAddr, key: &MacKey, msg: &NucToHost) {
    let mut out = [0u8; NUC_TO_HOST_MAX_WIRE];
    if let Ok(n) = seal(msg, Direction::NucToHost, key, &mut out) {
        // UDP: a failed send is a lost datagram, which the protocol tolerates.
        let _ = socket.send_to(&out[..n], to);
    }
}
