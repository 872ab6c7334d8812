//! The server's TCP listener, which owns what happens to a connection before HTTP sees it: at most
//! `max_connections_per_address` connections per IP address (more are closed at accept; loopback
//! peers are not limited unless `address_limits_on_loopback`), a first
//! request head within `request_timeout_secs` (a connection that sends none is closed), no Nagle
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

impl AddressGuard {
    /// The address counted.
    pub fn ip(&self) -> IpAddr {
        self.ip
    }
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

/// The listener axum serves from.
pub(crate) struct GuardedListener {
    inner: TcpListener,
    book: Arc<AddressBook>,
    per_address: usize,
    limit_loopback: bool,
    request_timeout: Duration,
    tls: Option<tokio_rustls::TlsAcceptor>,
    /// Reverse proxies: every client behind one shares its address, so it is not limited.
    proxies: TrustedProxies,
}

impl GuardedListener {
    /// `per_address` connections at most per IP address (loopback ones only if `limit_loopback`).
    pub fn new(inner: TcpListener, per_address: usize, limit_loopback: bool, request_timeout: Duration) -> Self {
        let proxies = TrustedProxies::default();
        Self { inner, book: Arc::default(), per_address, limit_loopback, request_timeout, tls: None, proxies }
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
            let deadline = Box::pin(sleep_until(Instant::now() + self.request_timeout));
            let stream = Transport::new(stream, self.tls.as_ref());
            let stream = GuardedStream { stream, _guard: guard, head: HeadWatch::Waiting { deadline, tail: 0 } };
            return (stream, peer);
        }
    }

    fn local_addr(&self) -> io::Result<SocketAddr> {
        self.inner.local_addr()
    }
}

/// Whether the first request head has arrived.
enum HeadWatch {
    /// Not yet: the deadline, and how many bytes of `\r\n\r\n` the data read so far ends with.
    Waiting {
        deadline: Pin<Box<Sleep>>,
        tail: usize,
    },
    Arrived,
}

impl HeadWatch {
    /// Follows `data` as it is read.
    fn saw(&mut self, data: &[u8]) {
        const END: &[u8] = b"\r\n\r\n";
        let HeadWatch::Waiting { tail, .. } = self else {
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
                *self = HeadWatch::Arrived;
                return;
            }
        }
    }
}

/// A connection with its address count and its request-head deadline.
pub(crate) struct GuardedStream {
    stream: Transport,
    _guard: AddressGuard,
    head: HeadWatch,
}

impl AsyncRead for GuardedStream {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let this = &mut *self;
        let before = buf.filled().len();
        match Pin::new(&mut this.stream).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                this.head.saw(&buf.filled()[before..]);
                Poll::Ready(Ok(()))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => {
                let late = match &mut this.head {
                    HeadWatch::Waiting { deadline, .. } => deadline.as_mut().poll(cx).is_ready(),
                    HeadWatch::Arrived => false,
                };
                if late {
                    let message = "no HTTP request head within the request timeout";
                    return Poll::Ready(Err(io::Error::new(io::ErrorKind::TimedOut, message)));
                }
                Poll::Pending
            }
        }
    }
}

impl AsyncWrite for GuardedStream {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, data: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, data)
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
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn the_head_ends_at_the_first_blank_line_even_across_reads() {
        let mut watch = HeadWatch::Waiting { deadline: Box::pin(sleep_until(Instant::now())), tail: 0 };
        watch.saw(b"GET / HTTP/1.1\r\nHost: x\r\n\r");
        assert!(matches!(watch, HeadWatch::Waiting { tail: 3, .. }));
        watch.saw(b"\n");
        assert!(matches!(watch, HeadWatch::Arrived));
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
