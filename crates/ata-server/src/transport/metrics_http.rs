//! `GET /metrics` (Prometheus text format) and `GET /healthz` over HTTP/1.

use std::convert::Infallible;
use std::sync::Arc;

use ata_backend_grpc::listen::{Acceptor, ListenLimits, http1};
use bytes::Bytes;
use http_body_util::Full;
use hyper::service::service_fn;
use hyper::{Request, Response, StatusCode};
use hyper_util::rt::TokioIo;
use tokio::net::TcpListener;
use tokio::sync::watch;

use crate::auth::BearerAuth;
use crate::metrics::Metrics;
use crate::shutdown::shutting_down;

async fn handle(
    metrics: Arc<Metrics>,
    auth: BearerAuth,
    req: Request<hyper::body::Incoming>,
) -> Result<Response<Full<Bytes>>, Infallible> {
    if req.uri().path() != "/healthz"
        && let Err(e) = auth.check_http(req.headers().get(hyper::header::AUTHORIZATION))
    {
        metrics.request("/metrics", e.code());
        return Ok(unauthorized("ata metrics"));
    }
    let response = match (req.method(), req.uri().path()) {
        (&hyper::Method::GET, "/metrics") => Response::builder()
            .header("content-type", "text/plain; version=0.0.4")
            .body(Full::new(Bytes::from(metrics.render()))),
        (&hyper::Method::GET, "/healthz") => {
            let up = metrics.backend_up.get() == 1;
            Response::builder()
                .status(if up { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE })
                .body(Full::new(Bytes::from_static(if up { b"ok\n" } else { b"backend down\n" })))
        }
        _ => Response::builder()
            .status(StatusCode::NOT_FOUND)
            .body(Full::new(Bytes::from_static(b"not found: try /metrics\n"))),
    };
    Ok(response.unwrap_or_else(|_| Response::new(Full::new(Bytes::new()))))
}

/// 401 with a Basic challenge for `realm` (a browser then asks for the token).
pub(crate) fn unauthorized(realm: &str) -> Response<Full<Bytes>> {
    let mut r = Response::new(Full::new(Bytes::from_static(
        b"unauthenticated: send `Authorization: Bearer <token>` (or Basic, token as password)\n",
    )));
    *r.status_mut() = StatusCode::UNAUTHORIZED;
    if let Ok(v) = hyper::header::HeaderValue::from_str(&format!("Basic realm=\"{realm}\"")) {
        r.headers_mut().insert(hyper::header::WWW_AUTHENTICATE, v);
    }
    r
}

/// Serves `GET /metrics` (and `GET /healthz`) on `listener` until `shutdown` turns true;
/// with `auth` on, `/metrics` needs the bearer token (`/healthz` stays open for probes).
pub async fn serve_metrics(
    listener: TcpListener,
    metrics: Arc<Metrics>,
    auth: BearerAuth,
    mut shutdown: watch::Receiver<bool>,
) {
    let limits = ListenLimits::HTTP;
    let mut acceptor = Acceptor::new(listener, "metrics", limits);
    loop {
        let (stream, _peer) = tokio::select! {
            a = acceptor.accept() => a,
            _ = shutting_down(&mut shutdown) => return,
        };
        let (metrics, auth) = (Arc::clone(&metrics), auth.clone());
        tokio::spawn(async move {
            let service = service_fn(move |req| handle(Arc::clone(&metrics), auth.clone(), req));
            if let Err(e) = http1(limits.first_bytes_within)
                .serve_connection(TokioIo::new(stream), service)
                .await
            {
                tracing::debug!(error = %e, "metrics connection ended with an error");
            }
        });
    }
}
