//! The accept loop both gRPC servers use (the coordinator's and the learner's stream,
//! issues #18 and #25): bounds on open connections in total and per peer address, a
//! handshake timeout, an idle timeout, TCP keepalive, and a back-off when the process is out
//! of file descriptors instead of a busy loop.
//!
//! - **Handshake**: a connection must send its first [`HANDSHAKE_BYTES`] bytes (the HTTP/2
//!   preface in plaintext, the start of a TLS ClientHello otherwise) within `handshake`,
//!   counted from accept (or within `idle` if that is shorter); trickling them in does not
//!   extend it (slowloris).
//! - **Idle**: after that, a connection that reads nothing for `idle` is closed. An HTTP/2
//!   client that is merely quiet (a watch subscriber) still answers the server's keepalive
//!   pings, which are sent more often than that, so only a silent or dead peer is cut off.
//! - **Limits**: at `max_connections` in total or `max_per_peer` from one address, a new
//!   connection takes the place of the oldest one still in its handshake (of that peer, or
//!   of any peer at the total limit); with none to evict it is closed at once. So idle TCP
//!   connections held open by one peer cannot lock an honest client out: it completes its
//!   handshake in milliseconds and evicts them.

use fairgne_core::shutdown::Shutdown;
use std::collections::{BTreeMap, HashMap};
use std::io;
use std::net::IpAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Waker};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio::time::{Instant, Sleep};
use tokio_stream::StreamExt as _;
use tonic::transport::server::{Connected, TcpConnectInfo, TcpIncoming};

/// Bytes a connection must send within the handshake timeout: the HTTP/2 client preface's
/// length (`PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n`); a TLS ClientHello is longer.
pub const HANDSHAKE_BYTES: usize = 24;

/// The accept loop's limits (each a flag of the binary that serves).
#[derive(Debug, Clone, Copy)]
pub struct ConnLimits {
    pub max_connections: usize,
    pub max_per_peer: usize,
    pub handshake: Duration,
    pub idle: Duration,
    pub tcp_keepalive: Duration,
}

impl ConnLimits {
    /// The defaults both servers start from: 512 connections, 128 per peer address, 10 s
    /// to send the handshake, 30 s idle, keepalive every 10 s.
    pub const DEFAULT: ConnLimits = ConnLimits {
        max_connections: 512,
        max_per_peer: 128,
        handshake: Duration::from_secs(10),
        idle: Duration::from_secs(30),
        tcp_keepalive: Duration::from_secs(10),
    };
}

/// What the accept loop did (for the metrics).
#[derive(Debug, Default)]
pub struct ConnStats {
    /// Connections open now.
    pub open: AtomicU64,
    pub accepted: AtomicU64,
    /// Closed at once: at a limit with no connection in its handshake to evict.
    pub refused: AtomicU64,
    /// Closed in their handshake to make room for a new connection.
    pub evicted: AtomicU64,
    /// Closed for not sending the handshake in time.
    pub handshake_timeouts: AtomicU64,
    /// Closed after reading nothing for the idle timeout.
    pub idle_timeouts: AtomicU64,
}

impl ConnStats {
    /// Connections by what became of them, as metric samples (`{outcome="…"}`): the same
    /// labels on both servers' pages.
    pub fn outcomes(&self) -> [(&'static str, f64); 5] {
        let v = |c: &AtomicU64| c.load(Ordering::Relaxed) as f64;
        [
            ("{outcome=\"accepted\"}", v(&self.accepted)),
            ("{outcome=\"refused\"}", v(&self.refused)),
            ("{outcome=\"evicted\"}", v(&self.evicted)),
            (
                "{outcome=\"handshake_timeout\"}",
                v(&self.handshake_timeouts),
            ),
            ("{outcome=\"idle_timeout\"}", v(&self.idle_timeouts)),
        ]
    }
}

/// One connection's mark in the registry: set to close it while it waits in its handshake.
#[derive(Debug, Default)]
struct Slot {
    evicted: AtomicBool,
    waker: Mutex<Option<Waker>>,
}

impl Slot {
    fn evict(&self) {
        self.evicted.store(true, Ordering::Release);
        if let Some(w) = self.waker.lock().unwrap_or_else(|e| e.into_inner()).take() {
            w.wake();
        }
    }
}

/// Open connections by peer, and those still in their handshake (oldest first).
#[derive(Debug, Default)]
struct Registry {
    open: usize,
    per_peer: HashMap<IpAddr, usize>,
    handshaking: BTreeMap<u64, (IpAddr, Arc<Slot>)>,
    next: u64,
}

impl Registry {
    /// Room for a connection from `peer` (registered as in its handshake), evicting one in
    /// its handshake if a limit is reached; `None` when there is none to evict.
    fn admit(
        &mut self,
        peer: IpAddr,
        limits: &ConnLimits,
        stats: &ConnStats,
    ) -> Option<(u64, Arc<Slot>)> {
        if self.per_peer.get(&peer).copied().unwrap_or(0) >= limits.max_per_peer
            && !self.evict_oldest(Some(peer), stats)
        {
            return None;
        }
        if self.open >= limits.max_connections && !self.evict_oldest(None, stats) {
            return None;
        }
        self.next += 1;
        self.open += 1;
        *self.per_peer.entry(peer).or_default() += 1;
        let slot = Arc::new(Slot::default());
        self.handshaking.insert(self.next, (peer, slot.clone()));
        Some((self.next, slot))
    }

    fn evict_oldest(&mut self, of: Option<IpAddr>, stats: &ConnStats) -> bool {
        let Some(serial) = self
            .handshaking
            .iter()
            .find(|(_, (p, _))| of.is_none_or(|o| o == *p))
            .map(|(s, _)| *s)
        else {
            return false;
        };
        let (peer, slot) = self.handshaking.remove(&serial).expect("found above");
        slot.evict();
        self.release(peer);
        stats.open.fetch_sub(1, Ordering::Relaxed);
        stats.evicted.fetch_add(1, Ordering::Relaxed);
        true
    }

    fn release(&mut self, peer: IpAddr) {
        self.open -= 1;
        if let Some(n) = self.per_peer.get_mut(&peer) {
            *n -= 1;
            if *n == 0 {
                self.per_peer.remove(&peer);
            }
        }
    }
}

#[derive(Debug)]
struct Shared {
    limits: ConnLimits,
    stats: Arc<ConnStats>,
    registry: Mutex<Registry>,
}

impl Shared {
    fn registry(&self) -> std::sync::MutexGuard<'_, Registry> {
        self.registry.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// An accepted connection: closed by the handshake and idle timeouts or by an eviction,
/// and counted against the limits until dropped.
pub struct Conn {
    inner: TcpStream,
    serial: u64,
    peer: IpAddr,
    /// Handshake bytes still to come (0: past the handshake).
    handshake_left: usize,
    deadline: Pin<Box<Sleep>>,
    slot: Arc<Slot>,
    shared: Arc<Shared>,
}

impl Conn {
    /// Bytes just read: the handshake's count, then the idle clock.
    fn count_read(&mut self, n: usize) {
        if self.handshake_left > 0 {
            self.handshake_left = self.handshake_left.saturating_sub(n);
            if self.handshake_left > 0 {
                return;
            }
            self.shared.registry().handshaking.remove(&self.serial);
        }
        let next = Instant::now() + self.shared.limits.idle;
        self.deadline.as_mut().reset(next);
    }

    fn closed(&self, kind: io::ErrorKind, why: &'static str) -> Poll<io::Result<()>> {
        Poll::Ready(Err(io::Error::new(kind, why)))
    }
}

impl Drop for Conn {
    fn drop(&mut self) {
        if self.slot.evicted.load(Ordering::Acquire) {
            return; // the eviction released it
        }
        let mut reg = self.shared.registry();
        reg.handshaking.remove(&self.serial);
        reg.release(self.peer);
        self.shared.stats.open.fetch_sub(1, Ordering::Relaxed);
    }
}

impl Connected for Conn {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.inner.connect_info()
    }
}

impl AsyncRead for Conn {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        if self.slot.evicted.load(Ordering::Acquire) {
            return self.closed(io::ErrorKind::ConnectionAborted, "evicted in its handshake");
        }
        let before = buf.filled().len();
        match Pin::new(&mut self.inner).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                let n = buf.filled().len() - before;
                if n > 0 {
                    self.count_read(n);
                }
                Poll::Ready(Ok(()))
            }
            Poll::Pending => {
                if self.handshake_left > 0 {
                    *self.slot.waker.lock().unwrap_or_else(|e| e.into_inner()) =
                        Some(cx.waker().clone());
                }
                match self.deadline.as_mut().poll(cx) {
                    Poll::Pending => Poll::Pending,
                    Poll::Ready(()) if self.handshake_left > 0 => {
                        let s = &self.shared.stats;
                        s.handshake_timeouts.fetch_add(1, Ordering::Relaxed);
                        self.closed(io::ErrorKind::TimedOut, "no handshake in time")
                    }
                    Poll::Ready(()) => {
                        let s = &self.shared.stats;
                        s.idle_timeouts.fetch_add(1, Ordering::Relaxed);
                        self.closed(io::ErrorKind::TimedOut, "connection idle for too long")
                    }
                }
            }
            other => other,
        }
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

/// Out of descriptors or memory: accepting again at once would only fail again.
fn is_resource_error(e: &io::Error) -> bool {
    // EMFILE 24, ENFILE 23, ENOBUFS 105, ENOMEM 12 (Linux).
    matches!(e.raw_os_error(), Some(24 | 23 | 105 | 12))
}

/// Registers `stream` under the limits, or `None` (closed at once, counted).
fn admit(stream: TcpStream, shared: &Arc<Shared>) -> Option<Conn> {
    let peer = stream.peer_addr().ok()?.ip();
    let limits = shared.limits;
    let serial = shared.registry().admit(peer, &limits, &shared.stats);
    let Some((serial, slot)) = serial else {
        let n = shared.stats.refused.fetch_add(1, Ordering::Relaxed) + 1;
        if n.is_power_of_two() {
            tracing::warn!(
                refused = n, %peer, max = limits.max_connections, max_per_peer = limits.max_per_peer,
                "connection limit reached with no connection in its handshake; closing new ones"
            );
        }
        return None;
    };
    shared.stats.open.fetch_add(1, Ordering::Relaxed);
    shared.stats.accepted.fetch_add(1, Ordering::Relaxed);
    Some(Conn {
        inner: stream,
        serial,
        peer,
        handshake_left: HANDSHAKE_BYTES,
        deadline: Box::pin(tokio::time::sleep(limits.handshake.min(limits.idle))),
        slot,
        shared: shared.clone(),
    })
}

/// Accepts until `stop`, handing connections to the server through the returned stream.
/// Call it inside the runtime that serves.
pub fn incoming(
    listener: TcpListener,
    limits: ConnLimits,
    stats: Arc<ConnStats>,
    stop: Shutdown,
) -> tokio_stream::wrappers::ReceiverStream<io::Result<Conn>> {
    let (tx, rx) = mpsc::channel(16);
    // Nagle's algorithm plus delayed ACKs would add ~40 ms to small unary replies.
    let mut accepted = TcpIncoming::from(listener)
        .with_nodelay(Some(true))
        .with_keepalive(Some(limits.tcp_keepalive));
    let shared = Arc::new(Shared {
        limits,
        stats,
        registry: Mutex::new(Registry::default()),
    });
    tokio::spawn(async move {
        let mut backoff = Duration::from_millis(10);
        loop {
            let next = tokio::select! {
                n = accepted.next() => n,
                () = stop.requested() => return,
            };
            let stream = match next {
                None => return,
                Some(Ok(s)) => {
                    backoff = Duration::from_millis(10);
                    s
                }
                Some(Err(e)) if is_resource_error(&e) => {
                    tracing::warn!(error = %e, retry_in_ms = backoff.as_millis() as u64, "accept failed: out of resources; backing off");
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(1));
                    continue;
                }
                Some(Err(e)) => {
                    // ECONNABORTED and the like concern one peer only.
                    tracing::debug!(error = %e, "accept failed");
                    continue;
                }
            };
            let Some(conn) = admit(stream, &shared) else {
                continue;
            };
            if tx.send(Ok(conn)).await.is_err() {
                return;
            }
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(rx)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};

    /// Limits with a `handshake` timeout (and an idle timeout 4 times longer).
    fn limits(max: usize, per_peer: usize, handshake: Duration) -> ConnLimits {
        ConnLimits {
            max_connections: max,
            max_per_peer: per_peer,
            handshake,
            idle: 4 * handshake,
            tcp_keepalive: Duration::from_secs(10),
        }
    }

    /// An echo server on the accept loop: every accepted connection echoes what it reads
    /// until the loop closes it.
    async fn echo(l: ConnLimits) -> (std::net::SocketAddr, Arc<ConnStats>, Shutdown) {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let stats = Arc::new(ConnStats::default());
        let stop = Shutdown::new();
        let mut conns = incoming(listener, l, stats.clone(), stop.clone());
        tokio::spawn(async move {
            while let Some(Ok(mut c)) = conns.next().await {
                tokio::spawn(async move {
                    let mut buf = [0u8; 64];
                    while let Ok(n @ 1..) = c.read(&mut buf).await {
                        if c.write_all(&buf[..n]).await.is_err() {
                            break;
                        }
                    }
                });
            }
        });
        (addr, stats, stop)
    }

    /// Whether the server closed `s` (a read ends) within `within`.
    async fn closed_within(s: &mut TcpStream, within: Duration) -> bool {
        let mut buf = [0u8; 64];
        loop {
            match tokio::time::timeout(within, s.read(&mut buf)).await {
                Err(_) => return false,
                Ok(Ok(0) | Err(_)) => return true,
                Ok(Ok(_)) => {}
            }
        }
    }

    #[tokio::test]
    async fn a_silent_or_trickling_connection_is_cut_at_the_handshake_timeout() {
        let (addr, stats, _stop) = echo(limits(16, 16, Duration::from_millis(400))).await;
        let mut silent = TcpStream::connect(addr).await.unwrap();
        let mut trickle = TcpStream::connect(addr).await.unwrap();
        let mut honest = TcpStream::connect(addr).await.unwrap();
        honest.write_all(&[b'x'; HANDSHAKE_BYTES]).await.unwrap();
        for _ in 0..5 {
            let _ = trickle.write_all(b"x").await;
            honest.write_all(b"y").await.unwrap();
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        assert!(closed_within(&mut silent, Duration::from_secs(3)).await);
        assert!(closed_within(&mut trickle, Duration::from_secs(3)).await);
        assert_eq!(stats.handshake_timeouts.load(Ordering::Relaxed), 2);
        // Past its handshake, the honest one lives on the idle clock (1.6 s): open while it
        // talks, well past the handshake timeout.
        for _ in 0..6 {
            honest.write_all(b"y").await.unwrap();
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
        assert!(!closed_within(&mut honest, Duration::from_millis(100)).await);
        assert!(closed_within(&mut honest, Duration::from_secs(4)).await);
        assert_eq!(stats.idle_timeouts.load(Ordering::Relaxed), 1);
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert_eq!(stats.open.load(Ordering::Relaxed), 0);
    }

    #[tokio::test]
    async fn a_new_connection_evicts_one_stuck_in_its_handshake_never_a_working_one() {
        // A long handshake timeout: here connections leave by eviction only.
        let (addr, stats, _stop) = echo(limits(100, 4, Duration::from_secs(30))).await;
        let mut working = TcpStream::connect(addr).await.unwrap();
        working.write_all(&[b'x'; HANDSHAKE_BYTES]).await.unwrap();
        let mut echoed = [0u8; HANDSHAKE_BYTES];
        working.read_exact(&mut echoed).await.unwrap();
        let mut idle = Vec::new();
        for _ in 0..10 {
            idle.push(TcpStream::connect(addr).await.unwrap());
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
        // 3 places beside the working one: 7 idle ones were evicted by later idle ones.
        assert_eq!(stats.evicted.load(Ordering::Relaxed), 7);
        assert_eq!(stats.open.load(Ordering::Relaxed), 4);
        let mut late = TcpStream::connect(addr).await.unwrap();
        late.write_all(&[b'z'; HANDSHAKE_BYTES]).await.unwrap();
        late.read_exact(&mut echoed).await.unwrap();
        assert_eq!(echoed, [b'z'; HANDSHAKE_BYTES]);
        working.write_all(b"still").await.unwrap();
        let mut five = [0u8; 5];
        working.read_exact(&mut five).await.unwrap();
        assert_eq!(&five, b"still");
        // Every place taken by a connection past its handshake: the next is refused.
        let mut more = Vec::new();
        for _ in 0..2 {
            let mut s = TcpStream::connect(addr).await.unwrap();
            s.write_all(&[b'w'; HANDSHAKE_BYTES]).await.unwrap();
            s.read_exact(&mut echoed).await.unwrap();
            more.push(s);
        }
        let mut refused = TcpStream::connect(addr).await.unwrap();
        assert!(closed_within(&mut refused, Duration::from_secs(1)).await);
        assert_eq!(stats.refused.load(Ordering::Relaxed), 1);
    }
}
