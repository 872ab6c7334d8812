//! The server's TCP listener, which owns what happens to a connection before HTTP sees it: at most
//! `max_connections_per_address` connections per IP address (more are closed at accept; loopback
//! peers are not limited unless `address_limits_on_loopback`), every request head whole within
//! `request_timeout_secs` of the connection opening or of its own first byte (so a silent
//! connection and a head trickled a byte at a time are closed), a keep-alive connection closed
//! after `keep_alive_secs` without a request (an upgraded WebSocket has its session's own
//! heartbeat and idle timeout instead), no Nagle
//! delay on small pose messages, a small kernel send buffer so that what a slow reader has in
//! flight stays bounded (the newest pose is what it gets, not a backlog), and TLS when configured
//! ([`super::tls`]).

use std::collections::HashMap;
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::extract::connect_info::Connected;
use axum::serve::{IncomingStream, Listener};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpListener;
use tokio::time::{Instant, Sleep, sleep_until};
use tracing::debug;

use super::forwarded::TrustedProxies;
use super::link::lock;
use super::tls::Transport;

/// The kernel send buffer asked for per connection (bytes; Linux doubles it for bookkeeping).
/// About ten MotionNet poses in JSON, where autotuning would allow megabytes (minutes of poses).
pub(crate) const SEND_BUFFER_BYTES: usize = 8 * 1024;

/// Open connections per IP address.
#[derive(Default)]
pub(crate) struct AddressBook {
    open: Mutex<HashMap<IpAddr, usize>>,
}

impl AddressBook {
    /// Counts one more connection from `ip` if it has fewer than `limit`; the guard un-counts it.
    pub fn admit(self: &Arc<Self>, ip: IpAddr, limit: usize) -> Option<AddressGuard> {
        let mut open = lock(&self.open);
        let count = open.entry(ip).or_insert(0);
        if *count >= limit {
            return None;
        }
        *count += 1;
        Some(AddressGuard { book: Arc::clone(self), ip })
    }

    /// Connections open from `ip`.
    #[cfg(test)]
    pub fn count(&self, ip: IpAddr) -> usize {
        lock(&self.open).get(&ip).copied().unwrap_or(0)
    }
}

/// One counted connection; dropping it un-counts it.
pub(crate) struct AddressGuard {
    book: Arc<AddressBook>,
    ip: IpAddr,
}

impl Drop for AddressGuard {
    fn drop(&mut self) {
        let mut open = lock(&self.book.open);
        if let Some(count) = open.get_mut(&self.ip) {
            *count = count.saturating_sub(1);
            if *count == 0 {
                open.remove(&self.ip);
            }
        }
    }
}

/// WebSocket connections that have not said hello yet: at most `per_address` from one address
/// (more are refused), and at most `total` in all, where a new one evicts the one waiting longest
/// (so that addresses holding their connections silent cannot take every slot for the hello
/// timeout: a real client says hello within milliseconds).
#[derive(Default)]
pub(crate) struct HelloQueue {
    inner: Mutex<HelloWaiters>,
}

#[derive(Default)]
struct HelloWaiters {
    per_address: HashMap<IpAddr, usize>,
    /// Each waiting connection by arrival, with what tells it it was evicted.
    waiting: std::collections::BTreeMap<u64, Arc<tokio::sync::Notify>>,
    next: u64,
}

/// Why a connection could not wait for its hello.
#[derive(Debug, PartialEq, Eq)]
pub(crate) struct AddressWaiting(pub usize);

impl HelloQueue {
    /// One more connection from `ip` waiting for its hello, if `ip` has fewer than `per_address`
    /// waiting; with `total` waiting already the oldest is evicted. The guard, and whether one was.
    pub fn admit(
        self: &Arc<Self>,
        ip: IpAddr,
        per_address: usize,
        total: usize,
    ) -> Result<(HelloGuard, bool), AddressWaiting> {
        let mut inner = lock(&self.inner);
        let count = inner.per_address.get(&ip).copied().unwrap_or(0);
        if count >= per_address {
            return Err(AddressWaiting(per_address));
        }
        let mut evicted = false;
        while inner.waiting.len() >= total.max(1) {
            let Some((_, oldest)) = inner.waiting.pop_first() else { break };
            oldest.notify_one();
            evicted = true;
        }
        *inner.per_address.entry(ip).or_insert(0) += 1;
        let seq = inner.next;
        inner.next += 1;
        let evict = Arc::new(tokio::sync::Notify::new());
        inner.waiting.insert(seq, Arc::clone(&evict));
        Ok((HelloGuard { queue: Arc::clone(self), ip, seq, evict }, evicted))
    }

    /// Connections waiting for their hello.
    #[cfg(test)]
    pub fn len(&self) -> usize {
        lock(&self.inner).waiting.len()
    }
}

/// A connection waiting for its hello; dropping it (hello said, or the connection gone) frees
/// its place.
pub(crate) struct HelloGuard {
    queue: Arc<HelloQueue>,
    ip: IpAddr,
    seq: u64,
    evict: Arc<tokio::sync::Notify>,
}

impl HelloGuard {
    /// The client's address.
    pub fn ip(&self) -> IpAddr {
        self.ip
    }

    /// Completes when a newer connection evicted this one.
    pub async fn evicted(&self) {
        self.evict.notified().await;
    }
}

impl Drop for HelloGuard {
    fn drop(&mut self) {
        let mut inner = lock(&self.queue.inner);
        inner.waiting.remove(&self.seq);
        if let Some(count) = inner.per_address.get_mut(&self.ip) {
            *count = count.saturating_sub(1);
            if *count == 0 {
                inner.per_address.remove(&self.ip);
            }
        }
    }
}

/// The listener axum serves from.
pub(crate) struct GuardedListener {
    inner: TcpListener,
    book: Arc<AddressBook>,
    per_address: usize,
    limit_loopback: bool,
    timeouts: Timeouts,
    tls: Option<tokio_rustls::TlsAcceptor>,
    /// Reverse proxies: every client behind one shares its address, so it is not limited.
    proxies: TrustedProxies,
}

impl GuardedListener {
    /// `per_address` connections at most per IP address (loopback ones only if `limit_loopback`).
    pub fn new(inner: TcpListener, per_address: usize, limit_loopback: bool, timeouts: Timeouts) -> Self {
        let proxies = TrustedProxies::default();
        Self { inner, book: Arc::default(), per_address, limit_loopback, timeouts, tls: None, proxies }
    }

    /// Connections from these proxies are not limited per address.
    pub fn with_proxies(self, proxies: TrustedProxies) -> Self {
        Self { proxies, ..self }
    }

    /// Every connection speaks TLS with `acceptor`.
    pub fn with_tls(self, acceptor: tokio_rustls::TlsAcceptor) -> Self {
        Self { tls: Some(acceptor), ..self }
    }
}

/// The per-address limit for `ip`: `limit`, or none for a loopback peer unless `limit_loopback`.
pub(crate) fn address_limit(ip: IpAddr, limit: usize, limit_loopback: bool) -> usize {
    if ip.is_loopback() && !limit_loopback { usize::MAX } else { limit }
}

/// The peer's address, for handlers (`ConnectInfo<PeerAddr>`).
#[derive(Clone, Copy, Debug)]
pub struct PeerAddr(pub SocketAddr);

impl Connected<IncomingStream<'_, GuardedListener>> for PeerAddr {
    fn connect_info(stream: IncomingStream<'_, GuardedListener>) -> Self {
        Self(*stream.remote_addr())
    }
}

impl Listener for GuardedListener {
    type Io = GuardedStream;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (GuardedStream, SocketAddr) {
        loop {
            let (stream, peer) = match self.inner.accept().await {
                Ok(accepted) => accepted,
                Err(e) => {
                    // Out of file descriptors and the like: wait a moment rather than spin.
                    debug!("accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            };
            let limit = if self.proxies.contains(peer.ip()) {
                usize::MAX
            } else {
                address_limit(peer.ip(), self.per_address, self.limit_loopback)
            };
            let Some(guard) = self.book.admit(peer.ip(), limit) else {
                debug!(%peer, "closed at accept: {} connections from this address already", self.per_address);
                continue;
            };
            let _ = stream.set_nodelay(true);
            let _ = socket2::SockRef::from(&stream).set_send_buffer_size(SEND_BUFFER_BYTES);
            let exchange = Exchange::new(self.timeouts);
            let stream = Transport::new(stream, self.tls.as_ref());
            let stream = GuardedStream { stream, _guard: guard, exchange };
            return (stream, peer);
        }
    }

    fn local_addr(&self) -> io::Result<SocketAddr> {
        self.inner.local_addr()
    }
}

/// How long an HTTP connection may take over a request head, and stay idle between requests.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Timeouts {
    pub head: Duration,
    pub idle: Duration,
}

/// Where a connection is in its HTTP exchange, for its timeouts.
#[derive(Debug, PartialEq, Eq)]
enum Phase {
    /// Waiting for a request head, which must be whole by the deadline (the head timeout after
    /// the connection opened or the head's first byte came); how many bytes of `\r\n\r\n` the
    /// data read so far ends with.
    Head { tail: usize },
    /// A head arrived; its response has not started (no deadline: the handler takes its time).
    Handling,
    /// The response is being written, then the connection idles: the deadline is the idle
    /// timeout after the last write; the next data read starts the next head.
    Responding,
    /// Switched protocols (a WebSocket): no deadline here.
    Upgraded,
}

/// A connection's phase and deadline.
struct Exchange {
    phase: Phase,
    deadline: Pin<Box<Sleep>>,
    timeouts: Timeouts,
}

impl Exchange {
    fn new(timeouts: Timeouts) -> Self {
        let deadline = Box::pin(sleep_until(Instant::now() + timeouts.head));
        Self { phase: Phase::Head { tail: 0 }, deadline, timeouts }
    }

    /// Follows `data` as it is read.
    fn read(&mut self, data: &[u8]) {
        const END: &[u8] = b"\r\n\r\n";
        if data.is_empty() {
            return;
        }
        if self.phase == Phase::Responding {
            self.phase = Phase::Head { tail: 0 };
            self.deadline.as_mut().reset(Instant::now() + self.timeouts.head);
        }
        let Phase::Head { tail } = &mut self.phase else {
            return;
        };
        for &byte in data {
            *tail = if byte == END[*tail] {
                *tail + 1
            } else if byte == END[0] {
                1
            } else {
                0
            };
            if *tail == END.len() {
                self.phase = Phase::Handling;
                return;
            }
        }
    }

    /// Follows `data` as it is written: the first write of a response starts with its status line.
    /// The deadline is polled here too, as the reader may not be polled again before it passes.
    fn wrote(&mut self, data: &[u8], cx: &mut Context<'_>) {
        if data.is_empty() {
            return;
        }
        match self.phase {
            Phase::Handling if data.starts_with(b"HTTP/1.1 101") => self.phase = Phase::Upgraded,
            Phase::Handling if data.starts_with(b"HTTP/1.1 100") => {}
            Phase::Handling | Phase::Responding => {
                self.phase = Phase::Responding;
                self.deadline.as_mut().reset(Instant::now() + self.timeouts.idle);
                let _ = self.deadline.as_mut().poll(cx);
            }
            Phase::Head { .. } | Phase::Upgraded => {}
        }
    }

    /// Whether the deadline passed while it counts (registers the waker otherwise).
    fn late(&mut self, cx: &mut Context<'_>) -> bool {
        matches!(self.phase, Phase::Head { .. } | Phase::Responding) && self.deadline.as_mut().poll(cx).is_ready()
    }
}

/// A connection with its address count and its request timeout.
pub(crate) struct GuardedStream {
    stream: Transport,
    _guard: AddressGuard,
    exchange: Exchange,
}

impl AsyncRead for GuardedStream {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let this = &mut *self;
        let before = buf.filled().len();
        match Pin::new(&mut this.stream).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                this.exchange.read(&buf.filled()[before..]);
                Poll::Ready(Ok(()))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => {
                if this.exchange.late(cx) {
                    let message = "no whole HTTP request head within the request timeout, or idle too long";
                    return Poll::Ready(Err(io::Error::new(io::ErrorKind::TimedOut, message)));
                }
                Poll::Pending
            }
        }
    }
}

impl AsyncWrite for GuardedStream {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, data: &[u8]) -> Poll<io::Result<usize>> {
        let this = &mut *self;
        let written = Pin::new(&mut this.stream).poll_write(cx, data);
        if let Poll::Ready(Ok(n)) = written {
            this.exchange.wrote(&data[..n], cx);
        }
        written
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = &mut *self;
        let written = Pin::new(&mut this.stream).poll_write_vectored(cx, bufs);
        if let Poll::Ready(Ok(n)) = written
            && n > 0
            && let Some(first) = bufs.iter().find(|b| !b.is_empty())
        {
            this.exchange.wrote(&first[..first.len().min(n)], cx);
        }
        written
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn each_head_and_each_idle_wait_has_a_deadline_and_an_upgrade_has_none() {
        let waker = futures_util::task::noop_waker();
        let cx = &mut Context::from_waker(&waker);
        let mut exchange = Exchange::new(Timeouts { head: Duration::from_secs(5), idle: Duration::from_secs(30) });
        exchange.read(b"GET / HTTP/1.1\r\nHost: x\r\n\r");
        assert_eq!(exchange.phase, Phase::Head { tail: 3 });
        exchange.read(b"\n");
        assert_eq!(exchange.phase, Phase::Handling, "the head ends at the first blank line, even across reads");
        exchange.wrote(b"HTTP/1.1 200 OK\r\n", cx);
        assert_eq!(exchange.phase, Phase::Responding, "a keep-alive connection's idle time counts");
        exchange.read(b"G");
        assert_eq!(exchange.phase, Phase::Head { tail: 0 }, "the next head has the head timeout from its first byte");
        exchange.read(b"ET /ws HTTP/1.1\r\n\r\n");
        exchange.wrote(b"HTTP/1.1 100 Continue\r\n\r\n", cx);
        assert_eq!(exchange.phase, Phase::Handling, "an interim response is not the response");
        exchange.wrote(b"HTTP/1.1 101 Switching Protocols\r\n", cx);
        assert_eq!(exchange.phase, Phase::Upgraded);
        exchange.read(b"\r\n\r\n");
        assert_eq!(exchange.phase, Phase::Upgraded, "WebSocket frames are no heads");
    }

    #[tokio::test]
    async fn a_full_hello_queue_evicts_its_oldest_and_an_address_gets_its_share() {
        let queue = Arc::new(HelloQueue::default());
        let ip = |last: u8| IpAddr::from([10, 0, 0, last]);
        let (first, evicted) = queue.admit(ip(1), 2, 3).unwrap();
        assert!(!evicted);
        let _second = queue.admit(ip(1), 2, 3).unwrap();
        assert_eq!(queue.admit(ip(1), 2, 3).err(), Some(AddressWaiting(2)), "its share is 2");
        let _third = queue.admit(ip(2), 2, 3).unwrap();
        let (_fourth, evicted) = queue.admit(ip(3), 2, 3).unwrap();
        assert!(evicted && queue.len() == 3);
        tokio::time::timeout(Duration::from_secs(1), first.evicted()).await.expect("the oldest is told");
        drop(first);
        assert!(queue.admit(ip(1), 2, 4).is_ok(), "its place is free once it is gone");
    }

    #[test]
    fn an_address_gets_at_most_its_limit_of_connections() {
        let book = Arc::new(AddressBook::default());
        let ip: IpAddr = [10, 0, 0, 7].into();
        let first = book.admit(ip, 2);
        let second = book.admit(ip, 2);
        assert!(first.is_some() && second.is_some() && book.admit(ip, 2).is_none());
        assert!(book.admit([10, 0, 0, 8].into(), 2).is_some(), "other addresses are not affected");
        drop(first);
        assert_eq!(book.count(ip), 1);
        assert!(book.admit(ip, 2).is_some());
    }
}
