//! Sockets for frame-sized messages: TCP_NODELAY and 4 MiB kernel buffers, so a 150 KB
//! frame goes out in one write and in one read instead of waiting on the default 16 KB send
//! buffer and 128 KB receive window.

use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::task::{Context, Poll};

use hyper_util::rt::TokioIo;
use tokio::net::{TcpListener, TcpSocket, TcpStream};
use tonic::transport::Uri;

/// Kernel socket buffer size requested on both ends.
pub const SOCKET_BUFFER: u32 = 4 << 20;

fn socket_for(addr: &SocketAddr) -> io::Result<TcpSocket> {
    let socket = if addr.is_ipv4() { TcpSocket::new_v4()? } else { TcpSocket::new_v6()? };
    // Best effort: the kernel caps them at net.core.{r,w}mem_max.
    let _ = socket.set_send_buffer_size(SOCKET_BUFFER);
    let _ = socket.set_recv_buffer_size(SOCKET_BUFFER);
    Ok(socket)
}

/// Binds a listener with large buffers (accepted sockets inherit them) and SO_REUSEADDR.
pub fn bind(addr: SocketAddr) -> io::Result<TcpListener> {
    let socket = socket_for(&addr)?;
    socket.set_reuseaddr(true)?;
    socket.bind(addr)?;
    socket.listen(1024)
}

/// Connects with large buffers and TCP_NODELAY.
pub async fn connect(addr: SocketAddr) -> io::Result<TcpStream> {
    let stream = socket_for(&addr)?.connect(addr).await?;
    stream.set_nodelay(true)?;
    Ok(stream)
}

/// A tonic connector using [`connect`] (resolves the URI's host on each connection).
#[derive(Debug, Clone, Copy, Default)]
pub struct Connector;

impl tonic::codegen::Service<Uri> for Connector {
    type Response = TokioIo<TcpStream>;
    type Error = io::Error;
    type Future = Pin<Box<dyn Future<Output = io::Result<Self::Response>> + Send>>;

    fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, uri: Uri) -> Self::Future {
        Box::pin(async move {
            let host = uri.host().ok_or_else(|| {
                io::Error::new(io::ErrorKind::InvalidInput, format!("no host in {uri}"))
            })?;
            let host = host.trim_start_matches('[').trim_end_matches(']');
            let port = uri.port_u16().unwrap_or(80);
            let mut last =
                io::Error::new(io::ErrorKind::NotFound, format!("{uri} resolves to nothing"));
            for addr in tokio::net::lookup_host((host, port)).await? {
                match connect(addr).await {
                    Ok(s) => return Ok(TokioIo::new(s)),
                    Err(e) => last = e,
                }
            }
            Err(last)
        })
    }
}

/// The socket path of a `unix:` backend address (`unix:///abs/path`, `unix:/abs/path` or
/// `unix:relative/path`, the forms grpc accepts), or `None` for other schemes.
pub fn unix_path(target: &str) -> Option<std::path::PathBuf> {
    let rest = target.strip_prefix("unix:")?;
    // grpc's forms: `unix://PATH` (the rest verbatim, `unix:///abs` for an absolute path) or
    // `unix:PATH`.
    Some(std::path::PathBuf::from(rest.strip_prefix("//").unwrap_or(rest)))
}

/// Binds a Unix-domain socket listener at `path`. A stale socket file left by a server that
/// is gone is replaced; any other existing file is an error (never deleted).
#[cfg(unix)]
pub fn bind_unix(path: &std::path::Path) -> io::Result<tokio::net::UnixListener> {
    use std::os::unix::fs::FileTypeExt;
    if let Ok(meta) = std::fs::symlink_metadata(path) {
        if !meta.file_type().is_socket() {
            return Err(io::Error::new(
                io::ErrorKind::AlreadyExists,
                format!("{}: exists and is not a socket", path.display()),
            ));
        }
        // A socket nobody accepts on is stale; a live one is left alone (bind then fails).
        if std::os::unix::net::UnixStream::connect(path).is_err() {
            std::fs::remove_file(path)?;
        }
    }
    tokio::net::UnixListener::bind(path)
        .map_err(|e| io::Error::new(e.kind(), format!("binding {}: {e}", path.display())))
}

/// Large kernel buffers on a Unix-domain stream (best effort): a frame-sized message then
/// goes in one write instead of blocking on the default ~208 KB send buffer.
#[cfg(unix)]
pub fn unix_buffers(stream: &tokio::net::UnixStream) {
    let socket = socket2::SockRef::from(stream);
    let _ = socket.set_send_buffer_size(SOCKET_BUFFER as usize);
    let _ = socket.set_recv_buffer_size(SOCKET_BUFFER as usize);
}

/// A tonic connector to one Unix-domain socket (the URI is ignored: the path is fixed), with
/// a connect timeout. Errors name the path.
#[cfg(unix)]
#[derive(Debug, Clone)]
pub struct UnixConnector {
    path: std::sync::Arc<std::path::PathBuf>,
    timeout: std::time::Duration,
}

#[cfg(unix)]
impl UnixConnector {
    /// Connects to `path`, giving up after `timeout`.
    pub fn new(path: std::path::PathBuf, timeout: std::time::Duration) -> Self {
        Self { path: std::sync::Arc::new(path), timeout }
    }
}

#[cfg(unix)]
impl tonic::codegen::Service<Uri> for UnixConnector {
    type Response = TokioIo<tokio::net::UnixStream>;
    type Error = io::Error;
    type Future = Pin<Box<dyn Future<Output = io::Result<Self::Response>> + Send>>;

    fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, _uri: Uri) -> Self::Future {
        let (path, timeout) = (self.path.clone(), self.timeout);
        Box::pin(async move {
            let named = |e: io::Error| {
                io::Error::new(e.kind(), format!("unix socket {}: {e}", path.display()))
            };
            match tokio::time::timeout(timeout, tokio::net::UnixStream::connect(path.as_path()))
                .await
            {
                Ok(Ok(s)) => {
                    unix_buffers(&s);
                    Ok(TokioIo::new(s))
                }
                Ok(Err(e)) => Err(named(e)),
                Err(_) => Err(named(io::Error::new(
                    io::ErrorKind::TimedOut,
                    format!("no connection within {timeout:?}"),
                ))),
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unix_paths() {
        let p = |s: &str| unix_path(s).map(|p| p.display().to_string());
        assert_eq!(p("unix:///tmp/a.sock").as_deref(), Some("/tmp/a.sock"));
        assert_eq!(p("unix:/tmp/a.sock").as_deref(), Some("/tmp/a.sock"));
        assert_eq!(p("unix:rel/a.sock").as_deref(), Some("rel/a.sock"));
        assert_eq!(p("unix://rel/a.sock").as_deref(), Some("rel/a.sock"));
        assert_eq!(p("http://h:1"), None);
    }
}
