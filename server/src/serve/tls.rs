//! TLS served by the server itself (`tls_cert`, `tls_key`: PEM files), so browsers reach it as
//! `https://` and `wss://` without a reverse proxy. [`Transport`] is a connection's byte stream,
//! plain or TLS; a TLS handshake runs inside the connection's first reads and writes, so a slow
//! handshake holds up only its own connection (and falls under the request-head timeout).

use std::future::Future;
use std::io;
use std::path::Path;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tokio_rustls::rustls::{self, ServerConfig};
use tokio_rustls::{Accept, TlsAcceptor, server::TlsStream};

/// Reads the certificate chain and key; the error names the file and what is wrong.
pub(crate) fn acceptor(cert: &Path, key: &Path) -> anyhow::Result<TlsAcceptor> {
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(cert)
        .and_then(|certs| certs.collect::<Result<_, _>>())
        .map_err(|e| anyhow::anyhow!("tls_cert {}: not a readable PEM certificate chain: {e}", cert.display()))?;
    if certs.is_empty() {
        anyhow::bail!("tls_cert {}: holds no certificate (expected PEM `BEGIN CERTIFICATE`)", cert.display());
    }
    let key_path = key;
    let key = PrivateKeyDer::from_pem_file(key_path)
        .map_err(|e| anyhow::anyhow!("tls_key {}: not a readable PEM private key: {e}", key_path.display()))?;
    // ring keeps the build lean (aws-lc-rs, which adds post-quantum key exchange, needs cmake);
    // rustls marks ring's provider deprecated for that reason only.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let mut config = ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| anyhow::anyhow!("TLS: {e}"))?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .map_err(|e| {
            anyhow::anyhow!(
                "tls_cert {} and tls_key {} do not make a TLS identity: {e}",
                cert.display(),
                key_path.display()
            )
        })?;
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(TlsAcceptor::from(Arc::new(config)))
}

/// A connection's byte stream.
pub(crate) enum Transport {
    /// Plain TCP.
    Plain(TcpStream),
    /// A TLS handshake under way.
    Handshaking(Box<Accept<TcpStream>>),
    /// TLS, after its handshake.
    Tls(Box<TlsStream<TcpStream>>),
    /// The handshake failed; every read and write fails.
    Failed,
}

impl Transport {
    /// A TLS connection when `acceptor` is given, else plain.
    pub fn new(stream: TcpStream, acceptor: Option<&TlsAcceptor>) -> Self {
        match acceptor {
            Some(acceptor) => Self::Handshaking(Box::new(acceptor.accept(stream))),
            None => Self::Plain(stream),
        }
    }

    /// Drives a handshake under way; ready once the stream can carry data.
    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match self {
            Self::Handshaking(accept) => match Pin::new(&mut **accept).poll(cx) {
                Poll::Ready(Ok(stream)) => {
                    *self = Self::Tls(Box::new(stream));
                    Poll::Ready(Ok(()))
                }
                Poll::Ready(Err(e)) => {
                    *self = Self::Failed;
                    Poll::Ready(Err(io::Error::new(e.kind(), format!("TLS handshake failed: {e}"))))
                }
                Poll::Pending => Poll::Pending,
            },
            Self::Failed => Poll::Ready(Err(io::Error::new(io::ErrorKind::NotConnected, "TLS handshake failed"))),
            Self::Plain(_) | Self::Tls(_) => Poll::Ready(Ok(())),
        }
    }
}

/// Settles the handshake, then runs `$call` on the ready stream.
macro_rules! ready_then {
    ($self:ident, $cx:ident, $stream:ident => $call:expr) => {{
        match $self.poll_ready($cx) {
            Poll::Ready(Ok(())) => {}
            Poll::Ready(Err(e)) => return Poll::Ready(Err(e)),
            Poll::Pending => return Poll::Pending,
        }
        match &mut *$self {
            Transport::Plain($stream) => $call,
            Transport::Tls($stream) => {
                let $stream = &mut **$stream;
                $call
            }
            Transport::Handshaking(_) | Transport::Failed => {
                Poll::Ready(Err(io::Error::new(io::ErrorKind::NotConnected, "TLS handshake not done")))
            }
        }
    }};
}

impl AsyncRead for Transport {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let this = &mut *self;
        ready_then!(this, cx, stream => Pin::new(stream).poll_read(cx, buf))
    }
}

impl AsyncWrite for Transport {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, data: &[u8]) -> Poll<io::Result<usize>> {
        let this = &mut *self;
        ready_then!(this, cx, stream => Pin::new(stream).poll_write(cx, data))
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let this = &mut *self;
        ready_then!(this, cx, stream => Pin::new(stream).poll_flush(cx))
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let this = &mut *self;
        ready_then!(this, cx, stream => Pin::new(stream).poll_shutdown(cx))
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = &mut *self;
        ready_then!(this, cx, stream => Pin::new(stream).poll_write_vectored(cx, bufs))
    }

    fn is_write_vectored(&self) -> bool {
        match self {
            Self::Plain(stream) => stream.is_write_vectored(),
            Self::Tls(stream) => stream.is_write_vectored(),
            Self::Handshaking(_) | Self::Failed => false,
        }
    }
}
