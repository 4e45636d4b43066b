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
