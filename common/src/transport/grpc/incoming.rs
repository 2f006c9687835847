//! The server's accepted connections, guarded: at most `max_connections`
//! open at once (one more is closed on arrival), and a connection that sends
//! nothing (no HTTP/2 preface, no TLS hello) within `handshake_timeout` is
//! closed. Without them, raw sockets that never speak held their file
//! descriptors for minutes, and about 20,000 of them starved every caller.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::server::{Connected, TcpConnectInfo};

/// The limits on connections.
#[derive(Clone, Copy, Debug)]
pub struct ConnectionLimits {
    /// Connections open at once; one more is closed on arrival.
    pub max_connections: usize,
    /// How soon a new connection must send its first bytes.
    pub handshake_timeout: Duration,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        ConnectionLimits { max_connections: 1024, handshake_timeout: Duration::from_secs(5) }
    }
}

/// An accepted connection, counted while it lives.
pub struct Guarded {
    stream: TcpStream,
    open: Arc<AtomicUsize>,
}

impl Drop for Guarded {
    fn drop(&mut self) {
        self.open.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Connected for Guarded {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.stream.connect_info()
    }
}

impl AsyncRead for Guarded {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for Guarded {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

/// Accepts on `listener` (inside a tokio runtime) and yields the
/// connections that have spoken within the handshake timeout, while fewer
/// than `max_connections` are open.
pub fn guarded(listener: TcpListener, limits: ConnectionLimits) -> ReceiverStream<std::io::Result<Guarded>> {
    let (tx, rx) = mpsc::channel(64);
    let open = Arc::new(AtomicUsize::new(0));
    tokio::spawn(async move {
        let mut last_said = None::<Instant>;
        loop {
            let (stream, peer) = match listener.accept().await {
                Ok(c) => c,
                // Out of descriptors, or a connection reset before accept:
                // wait a little rather than spin, and go on.
                Err(e) => {
                    tracing::warn!(error = %e, "gRPC: accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            };
            if open.load(Ordering::SeqCst) >= limits.max_connections {
                if last_said.is_none_or(|t| t.elapsed() >= Duration::from_secs(10)) {
                    tracing::warn!(
                        max = limits.max_connections,
                        %peer,
                        "gRPC: connection limit reached; closing new connections until some end"
                    );
                    last_said = Some(Instant::now());
                }
                continue;
            }
            let _ = stream.set_nodelay(true);
            open.fetch_add(1, Ordering::SeqCst);
            let guarded = Guarded { stream, open: open.clone() };
            let to_server = tx.clone();
            tokio::spawn(async move {
                // The client speaks first (the HTTP/2 preface or a TLS
                // hello): wait for a byte, leaving it for the server to read.
                let mut first = [0u8; 1];
                match tokio::time::timeout(limits.handshake_timeout, guarded.stream.peek(&mut first)).await {
                    Ok(Ok(n)) if n > 0 => {
                        let _ = to_server.send(Ok(guarded)).await;
                    }
                    _ => tracing::debug!(%peer, "gRPC: a connection said nothing in time; closed"),
                }
            });
            if tx.is_closed() {
                return;
            }
        }
    });
    ReceiverStream::new(rx)
}
