//! Hardened accepting for every listener (gRPC, openpi, live view, metrics): a cap on open
//! connections, a deadline for the first bytes (an HTTP/2 preface or HTTP/1 request head),
//! an idle timeout, and accept errors (EMFILE at the descriptor limit, ...) that back off
//! instead of spinning, logged at most once per [`LOG_EVERY`] with a count of the rest.

use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};
use tokio::time::Sleep;

/// Accept errors are logged at most this often per listener.
pub const LOG_EVERY: Duration = Duration::from_secs(10);

/// First wait after a failed accept; doubled per failure in a row up to [`MAX_BACKOFF`].
pub const MIN_BACKOFF: Duration = Duration::from_millis(10);

/// Longest wait after failed accepts.
pub const MAX_BACKOFF: Duration = Duration::from_secs(1);

/// What one listener allows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ListenLimits {
    /// Most connections open at once; more wait in the kernel's backlog.
    pub max_connections: usize,
    /// The first `first_bytes` bytes must arrive within this long of the accept.
    pub first_bytes_within: Duration,
    /// How many bytes [`ListenLimits::first_bytes_within`] waits for (24: the HTTP/2 preface).
    pub first_bytes: usize,
    /// A connection with neither a read nor a write for this long is closed.
    pub idle: Duration,
}

impl ListenLimits {
    /// gRPC: 1024 connections, the 24-byte HTTP/2 preface within 10 s, 120 s idle (the
    /// server pings every 30 s, so a live client is never idle that long).
    pub const GRPC: Self = Self {
        max_connections: 1024,
        first_bytes_within: Duration::from_secs(10),
        first_bytes: 24,
        idle: Duration::from_secs(120),
    };

    /// HTTP/1 pages and `/metrics`: 64 connections, a request's first byte within 10 s (its
    /// whole head: hyper's header timeout, [`http1`]), 30 s idle.
    pub const HTTP: Self = Self {
        max_connections: 64,
        first_bytes_within: Duration::from_secs(10),
        first_bytes: 1,
        idle: Duration::from_secs(30),
    };
}

/// A hyper HTTP/1 connection builder with a timer, so that its header-read timeout (the
/// whole request head within `header_timeout`) applies.
pub fn http1(header_timeout: Duration) -> hyper::server::conn::http1::Builder {
    let mut b = hyper::server::conn::http1::Builder::new();
    b.timer(hyper_util::rt::TokioTimer::new()).header_read_timeout(header_timeout);
    b
}

/// Accepts connections from one listener within [`ListenLimits`].
pub struct Acceptor {
    listener: TcpListener,
    limits: ListenLimits,
    permits: Arc<Semaphore>,
    name: &'static str,
    backoff: Duration,
    last_log: Option<Instant>,
    suppressed: u64,
}

impl Acceptor {
    /// Accepts from `listener` (named `name` in logs) within `limits`.
    pub fn new(listener: TcpListener, name: &'static str, limits: ListenLimits) -> Self {
        let permits = Arc::new(Semaphore::new(limits.max_connections.max(1)));
        Self {
            listener,
            limits,
            permits,
            name,
            backoff: MIN_BACKOFF,
            last_log: None,
            suppressed: 0,
        }
    }

    /// The address it listens on.
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// The next connection, once one is free under the cap (TCP_NODELAY set). Never fails:
    /// accept errors are backed off and logged here.
    pub async fn accept(&mut self) -> (Guarded<TcpStream>, SocketAddr) {
        loop {
            let Ok(permit) = Arc::clone(&self.permits).acquire_owned().await else {
                unreachable!("the semaphore is never closed")
            };
            match self.listener.accept().await {
                Ok((stream, peer)) => {
                    self.backoff = MIN_BACKOFF;
                    let _ = stream.set_nodelay(true);
                    return (Guarded::new(stream, permit, &self.limits), peer);
                }
                Err(e) => {
                    drop(permit);
                    self.failed(&e);
                    // A connection reset before accept is not the listener's problem.
                    if e.kind() != io::ErrorKind::ConnectionAborted {
                        tokio::time::sleep(self.backoff).await;
                        self.backoff = (self.backoff * 2).min(MAX_BACKOFF);
                    }
                }
            }
        }
    }

    fn failed(&mut self, e: &io::Error) {
        let now = Instant::now();
        if self.last_log.is_some_and(|t| now.duration_since(t) < LOG_EVERY) {
            self.suppressed += 1;
            return;
        }
        tracing::warn!(
            listener = self.name,
            error = %e,
            suppressed = self.suppressed,
            backoff_ms = self.backoff.as_millis() as u64,
            "accept failed (at the descriptor limit?); backing off"
        );
        self.last_log = Some(now);
        self.suppressed = 0;
    }

    /// The accepted connections as a stream (for tonic's `serve_with_incoming`), accepted by
    /// a task that ends when the stream is dropped.
    pub fn into_stream(
        mut self,
    ) -> tokio_stream::wrappers::ReceiverStream<io::Result<Guarded<TcpStream>>> {
        let (tx, rx) = mpsc::channel(1);
        tokio::spawn(async move {
            loop {
                let accepted = tokio::select! {
                    a = self.accept() => a,
                    _ = tx.closed() => return,
                };
                if tx.send(Ok(accepted.0)).await.is_err() {
                    return;
                }
            }
        });
        tokio_stream::wrappers::ReceiverStream::new(rx)
    }
}

/// A connection that holds its listener's slot until dropped and fails with `TimedOut` when
/// its first bytes are late or it sits idle (see [`ListenLimits`]).
pub struct Guarded<S> {
    inner: S,
    _permit: OwnedSemaphorePermit,
    timer: Pin<Box<Sleep>>,
    first_bytes_left: usize,
    idle: Duration,
}

impl<S> Guarded<S> {
    fn new(inner: S, permit: OwnedSemaphorePermit, limits: &ListenLimits) -> Self {
        Self {
            inner,
            _permit: permit,
            timer: Box::pin(tokio::time::sleep(limits.first_bytes_within)),
            first_bytes_left: limits.first_bytes,
            idle: limits.idle,
        }
    }

    /// The wrapped connection.
    pub fn get_ref(&self) -> &S {
        &self.inner
    }

    fn progressed(&mut self) {
        if self.first_bytes_left == 0 {
            let at = tokio::time::Instant::now() + self.idle;
            if self.timer.deadline() < at {
                self.timer.as_mut().reset(at);
            }
        }
    }

    fn expired(&mut self, cx: &mut Context<'_>) -> Poll<io::Error> {
        match self.timer.as_mut().poll(cx) {
            Poll::Ready(()) => Poll::Ready(io::Error::new(
                io::ErrorKind::TimedOut,
                if self.first_bytes_left > 0 {
                    "no request within the first-bytes deadline"
                } else {
                    "connection idle past its timeout"
                },
            )),
            Poll::Pending => Poll::Pending,
        }
    }
}

impl<S: AsyncRead + Unpin> AsyncRead for Guarded<S> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        match Pin::new(&mut self.inner).poll_read(cx, buf) {
            Poll::Ready(r) => {
                let n = buf.filled().len() - before;
                if n > 0 {
                    if self.first_bytes_left > 0 {
                        self.first_bytes_left = self.first_bytes_left.saturating_sub(n);
                        if self.first_bytes_left == 0 {
                            let at = tokio::time::Instant::now() + self.idle;
                            self.timer.as_mut().reset(at);
                        }
                    } else {
                        self.progressed();
                    }
                }
                Poll::Ready(r)
            }
            Poll::Pending => self.expired(cx).map(Err),
        }
    }
}

impl<S: AsyncWrite + Unpin> AsyncWrite for Guarded<S> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        match Pin::new(&mut self.inner).poll_write(cx, buf) {
            Poll::Ready(r) => {
                self.progressed();
                Poll::Ready(r)
            }
            Poll::Pending => self.expired(cx).map(Err),
        }
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        match Pin::new(&mut self.inner).poll_write_vectored(cx, bufs) {
            Poll::Ready(r) => {
                self.progressed();
                Poll::Ready(r)
            }
            Poll::Pending => self.expired(cx).map(Err),
        }
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

impl tonic::transport::server::Connected for Guarded<TcpStream> {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.inner.connect_info()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    #[tokio::test]
    async fn late_first_bytes_and_idle_connections_time_out_and_free_their_slot() {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let limits = ListenLimits {
            max_connections: 1,
            first_bytes_within: Duration::from_millis(100),
            first_bytes: 2,
            idle: Duration::from_millis(200),
        };
        let mut acceptor = Acceptor::new(listener, "test", limits);
        let _silent = TcpStream::connect(addr).await.unwrap();
        let (mut conn, _) = acceptor.accept().await;
        let mut buf = [0u8; 8];
        let e = conn.read(&mut buf).await.unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::TimedOut);
        drop(conn);
        // The slot is free again; this one talks, then goes quiet.
        let mut talker = TcpStream::connect(addr).await.unwrap();
        talker.write_all(b"hi").await.unwrap();
        let (mut conn, _) = acceptor.accept().await;
        assert_eq!(conn.read(&mut buf).await.unwrap(), 2);
        let start = Instant::now();
        let e = conn.read(&mut buf).await.unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::TimedOut);
        assert!(start.elapsed() >= Duration::from_millis(150));
    }
}
