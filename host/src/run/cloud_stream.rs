//! The point-cloud stream from the bench's simulator (a separate process) to `avp run`:
//! TCP on localhost, the bench serves, the host connects.
//!
//! The wire format (the hello, then length-prefixed frames of `t_us`, `n` and `n` points) is
//! [`avp_protocol::cloud_stream`], specified in `protocol/README.md` section 12; this module
//! is the sockets around it.
//!
//! Time crosses the process boundary as `CLOCK_MONOTONIC`, because each process's host time
//! ([`avp_protocol::host_time`]) counts from its own start: [`monotonic_from_host`] and
//! [`host_from_monotonic`] convert. The server keeps only the newest cloud for a slow client
//! (clouds are state, not a log) and waits for the next client when one leaves.

use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::time::Duration;

use avp_protocol::cloud_stream::{self as wire, CloudBody, CloudFrameError, HELLO};
use avp_protocol::host_time;

pub use avp_protocol::cloud_stream::{DEFAULT_PORT, MAX_POINTS};

/// One cloud on the wire, stamped in the sender's host time.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamCloud {
    /// Capture time, host µs of the process that holds it.
    pub t_host_us: u64,
    /// Points, metres.
    pub points: Vec<[f32; 3]>,
}

/// Errors of the stream.
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    /// The socket failed.
    #[error("cloud stream: {0}")]
    Io(#[from] io::Error),
    /// The peer is not an avp cloud server of this version.
    #[error("cloud stream: the server did not say hello (got {0:02x?})")]
    BadHello([u8; 8]),
    /// A frame that cannot be right.
    #[error("cloud stream: malformed frame ({0})")]
    Malformed(#[from] CloudFrameError),
}

/// `CLOCK_MONOTONIC` now, µs.
pub fn monotonic_now_us() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec we own; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000 + ts.tv_nsec as u64 / 1_000
}

/// `CLOCK_MONOTONIC` minus this process's host time, µs (read both back to back).
fn host_offset_us() -> i128 {
    let h = host_time::now_us();
    let m = monotonic_now_us();
    i128::from(m) - i128::from(h)
}

/// This process's host time → the wire clock.
pub fn monotonic_from_host(t_host_us: u64) -> u64 {
    (i128::from(t_host_us) + host_offset_us()).max(0) as u64
}

/// The wire clock → this process's host time (0 for an instant before this process began).
pub fn host_from_monotonic(t_mono_us: u64) -> u64 {
    (i128::from(t_mono_us) - host_offset_us()).max(0) as u64
}

/// Encodes one frame (the capture time already on the wire clock); a cloud of more than
/// [`MAX_POINTS`] is refused (the client would refuse it).
pub fn encode_frame(
    t_mono_us: u64,
    points: &[[f32; 3]],
    out: &mut Vec<u8>,
) -> Result<(), CloudFrameError> {
    out.clear();
    out.extend_from_slice(&wire::encode_header(t_mono_us, points.len())?);
    for &p in points {
        out.extend_from_slice(&wire::encode_point(p));
    }
    Ok(())
}

/// One frame on the stream: its monotonic time in µs and its points.
pub type StreamFrame = (u64, Vec<[f32; 3]>);

/// Reads one frame: `(t_mono_us, points)`; `Ok(None)` at a clean end of stream.
pub fn read_frame(r: &mut impl Read) -> Result<Option<StreamFrame>, StreamError> {
    let mut len = [0u8; wire::LENGTH_BYTES];
    match r.read_exact(&mut len) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e.into()),
    }
    // Checked before allocating: a hostile length cannot ask for more than the largest cloud.
    let mut body = vec![0u8; wire::body_len(len)?];
    r.read_exact(&mut body)?;
    let body = CloudBody::decode(&body)?;
    Ok(Some((body.t_mono_us, body.points().collect())))
}

/// What [`serve`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ServeReport {
    /// Clients that connected.
    pub clients: u64,
    /// Clouds written to a client.
    pub sent: u64,
    /// Clouds dropped: no client, or a newer cloud was already waiting.
    pub dropped: u64,
}

/// The bench's side: accepts clients on `listener` and sends each cloud from `rx` (stamped
/// in this process's host time) to the connected client. Returns when `rx`'s senders are all
/// gone. One client at a time; a newer client replaces an older one.
pub fn serve(listener: TcpListener, rx: Receiver<StreamCloud>) -> io::Result<ServeReport> {
    listener.set_nonblocking(true)?;
    let mut report = ServeReport::default();
    let mut client: Option<TcpStream> = None;
    let mut buf = Vec::new();
    loop {
        accept(&listener, &mut client, &mut report);
        let cloud = match rx.recv_timeout(Duration::from_millis(20)) {
            Ok(c) => c,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => return Ok(report),
        };
        // Only the newest cloud matters to the controller.
        let mut newest = cloud;
        while let Ok(c) = rx.try_recv() {
            report.dropped += 1;
            newest = c;
        }
        let Some(stream) = client.as_mut() else {
            report.dropped += 1;
            continue;
        };
        if let Err(e) = encode_frame(
            monotonic_from_host(newest.t_host_us),
            &newest.points,
            &mut buf,
        ) {
            tracing::warn!("cloud stream: {e}; cloud dropped");
            report.dropped += 1;
            continue;
        }
        match stream.write_all(&buf) {
            Ok(()) => report.sent += 1,
            Err(_) => {
                report.dropped += 1;
                client = None;
            }
        }
    }
}

fn accept(listener: &TcpListener, client: &mut Option<TcpStream>, report: &mut ServeReport) {
    while let Ok((mut stream, peer)) = listener.accept() {
        let ok = stream
            .set_nonblocking(false)
            .and_then(|()| stream.set_nodelay(true))
            .and_then(|()| stream.set_write_timeout(Some(Duration::from_millis(500))))
            .and_then(|()| stream.write_all(&HELLO));
        if ok.is_ok() {
            tracing::info!(%peer, "cloud stream client connected");
            report.clients += 1;
            *client = Some(stream);
        }
    }
}

/// A thread that serves on `addr` (port 0: any); returns the bound address. Handy for the
/// bench and for tests.
pub fn spawn_server(
    addr: impl ToSocketAddrs,
    rx: Receiver<StreamCloud>,
) -> io::Result<(SocketAddr, std::thread::JoinHandle<io::Result<ServeReport>>)> {
    let listener = TcpListener::bind(addr)?;
    let local = listener.local_addr()?;
    let thread = std::thread::Builder::new()
        .name("cloud-server".into())
        .spawn(move || serve(listener, rx))?;
    Ok((local, thread))
}

/// The host's side: connects (and reconnects) to the server and yields clouds stamped in this
/// process's host time.
pub struct CloudClient {
    address: String,
    stream: Option<TcpStream>,
    stop: Arc<AtomicBool>,
    /// Connections made so far.
    pub connects: u64,
}

impl CloudClient {
    /// A client for `address` (`host:port`); it connects on the first [`Self::next`].
    pub fn new(address: impl Into<String>, stop: Arc<AtomicBool>) -> Self {
        Self {
            address: address.into(),
            stream: None,
            stop,
            connects: 0,
        }
    }

    fn connect(&mut self) -> Result<(), StreamError> {
        let addr =
            self.address.to_socket_addrs()?.next().ok_or_else(|| {
                io::Error::new(io::ErrorKind::NotFound, "address did not resolve")
            })?;
        let mut stream = TcpStream::connect_timeout(&addr, Duration::from_millis(500))?;
        stream.set_read_timeout(Some(Duration::from_millis(500)))?;
        let mut hello = [0u8; 8];
        stream.read_exact(&mut hello)?;
        if hello != HELLO {
            return Err(StreamError::BadHello(hello));
        }
        stream.set_read_timeout(None)?;
        self.stream = Some(stream);
        self.connects += 1;
        Ok(())
    }

    /// The next cloud; waits (reconnecting with back-off) until one arrives or the stop flag
    /// is set (then `None`). Connection errors are logged, not returned: the point-cloud
    /// watchdog is what tells the operator.
    pub fn next_cloud(&mut self) -> Option<StreamCloud> {
        let mut backoff = Duration::from_millis(20);
        while !self.stop.load(Ordering::Relaxed) {
            if self.stream.is_none() {
                if let Err(e) = self.connect() {
                    tracing::debug!("cloud stream {}: {e}", self.address);
                    std::thread::sleep(backoff);
                    backoff = (backoff * 2).min(Duration::from_millis(500));
                    continue;
                }
            }
            let stream = self.stream.as_mut()?;
            match wait_readable(stream) {
                Ok(true) => {}
                Ok(false) => continue,
                Err(_) => {
                    tracing::warn!("cloud stream {} closed; reconnecting", self.address);
                    self.stream = None;
                    continue;
                }
            }
            // Once a frame has begun, a stall inside it is a broken stream: reconnect rather
            // than resynchronise inside the byte stream.
            let _ = stream.set_read_timeout(Some(Duration::from_secs(2)));
            match read_frame(stream) {
                Ok(Some((t_mono, points))) => {
                    return Some(StreamCloud {
                        t_host_us: host_from_monotonic(t_mono),
                        points,
                    })
                }
                Ok(None) | Err(_) => {
                    tracing::warn!("cloud stream {} closed; reconnecting", self.address);
                    self.stream = None;
                }
            }
        }
        None
    }
}

/// Waits up to 200 ms for a byte (so the stop flag is seen): `Ok(false)` on timeout, an error
/// once the peer has closed.
fn wait_readable(stream: &mut TcpStream) -> io::Result<bool> {
    stream.set_read_timeout(Some(Duration::from_millis(200)))?;
    match stream.peek(&mut [0u8; 1]) {
        Ok(0) => Err(io::ErrorKind::UnexpectedEof.into()),
        Ok(_) => Ok(true),
        Err(e)
            if matches!(
                e.kind(),
                io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
            ) =>
        {
            Ok(false)
        }
        Err(e) => Err(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_bad_ones_are_refused() {
        let pts = vec![[0.1, -0.2, 0.3], [1.0, 2.0, 3.0]];
        let mut buf = Vec::new();
        encode_frame(123_456, &pts, &mut buf).unwrap();
        assert_eq!(buf.len(), 4 + 12 + 24);
        let (t, got) = read_frame(&mut &buf[..]).unwrap().unwrap();
        assert_eq!((t, got), (123_456, pts));
        assert!(read_frame(&mut &[][..]).unwrap().is_none());
        let mut bad = buf.clone();
        bad[0] = 13;
        assert!(matches!(
            read_frame(&mut &bad[..]),
            Err(StreamError::Malformed(_))
        ));
        let mut bad = buf;
        bad[12] = 5; // n = 5 in a 2-point frame
        assert!(matches!(
            read_frame(&mut &bad[..]),
            Err(StreamError::Malformed(_))
        ));
    }

    #[test]
    fn host_time_survives_the_wire_clock() {
        let t = host_time::now_us() + 5_000;
        let back = host_from_monotonic(monotonic_from_host(t));
        assert!(back.abs_diff(t) < 100, "{back} vs {t}");
    }

    #[test]
    fn a_client_receives_what_the_server_sends() {
        let (tx, rx) = std::sync::mpsc::channel();
        let (addr, server) = spawn_server("127.0.0.1:0", rx).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let mut client = CloudClient::new(addr.to_string(), stop);
        let received = Arc::new(AtomicBool::new(false));
        let done = received.clone();
        // A cloud every 10 ms (a camera's pace) until the client has one, however late it
        // connects; what was sent when, for the check.
        let sender = std::thread::spawn(move || {
            let mut sent = Vec::new();
            let deadline = std::time::Instant::now() + Duration::from_secs(30);
            while !done.load(Ordering::Relaxed) && std::time::Instant::now() < deadline {
                let t = host_time::now_us();
                let _ = tx.send(StreamCloud {
                    t_host_us: t,
                    points: vec![[sent.len() as f32, 0.0, 0.0]; 3],
                });
                sent.push(t);
                std::thread::sleep(Duration::from_millis(10));
            }
            sent
        });
        let cloud = client.next_cloud().unwrap();
        received.store(true, Ordering::Relaxed);
        let sent = sender.join().unwrap();
        assert_eq!(cloud.points.len(), 3);
        // Its stamp is the one it was sent with, through the wire's monotonic clock.
        let k = cloud.points[0][0] as usize;
        assert!(
            sent.get(k)
                .is_some_and(|t| t.abs_diff(cloud.t_host_us) < 100),
            "cloud {k} stamped {} µs, sent at {:?}",
            cloud.t_host_us,
            sent.get(k)
        );
        let report = server.join().unwrap().unwrap();
        assert_eq!(report.clients, 1);
        assert!(report.sent >= 1);
    }
}
