//! The live view over HTTP: `GET /` (the page, HTML + JS embedded, no external resources),
//! `GET /api/episodes` (JSON), `GET /api/episodes/{id}/{camera}/{frame|attention|action|guided}.png`.
//! `{id}` is the episode's [view id](crate::live_view::LiveView::view_id), never its episode
//! id. With a bearer token configured, every endpoint needs it (`Authorization: Bearer`, or
//! Basic with the token as password: a browser asks for it).

use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::Arc;

use anyhow::Context;
use ata_backend_grpc::listen::{Acceptor, ListenLimits, http1};
use bytes::Bytes;
use http_body_util::Full;
use hyper::service::service_fn;
use hyper::{Request, Response, StatusCode};
use hyper_util::rt::TokioIo;
use serde_json::{Value, json};
use tokio::net::TcpListener;
use tokio::sync::watch;

use crate::app::App;
use crate::auth::BearerAuth;
use crate::live_view::LiveView;
use crate::report::Strategy;
use crate::shutdown::shutting_down;
use crate::transport::metrics_http::unauthorized;

const PAGE: &str = include_str!("live_view.html");

fn response(status: StatusCode, content_type: &'static str, body: Bytes) -> Response<Full<Bytes>> {
    let mut r = Response::new(Full::new(body));
    *r.status_mut() = status;
    let h = r.headers_mut();
    h.insert(hyper::header::CONTENT_TYPE, hyper::header::HeaderValue::from_static(content_type));
    h.insert(hyper::header::CACHE_CONTROL, hyper::header::HeaderValue::from_static("no-store"));
    r
}

fn not_found(what: &'static str) -> Response<Full<Bytes>> {
    response(
        StatusCode::NOT_FOUND,
        "text/plain; charset=utf-8",
        Bytes::from_static(what.as_bytes()),
    )
}

/// An open episode's counters and its own guidance, in words.
fn counters(app: &App, id: &str) -> Option<Value> {
    let session = app.sessions.get(id).ok()?;
    let s = session.summary();
    let applied: serde_json::Map<String, Value> =
        s.applied_steps.iter().map(|(k, v)| (k.name().to_string(), json!(v))).collect();
    Some(json!({
        "steps": s.steps, "guided_steps": s.guided_steps,
        "attention_steps": s.steps_with(Strategy::Attention),
        "action_steps": s.steps_with(Strategy::Action), "applied_steps": applied,
        "fail_open": s.fail_open, "errors": s.errors,
        "guidance": session.guidance.describe(),
    }))
}

async fn handle(
    app: Arc<App>,
    view: Arc<LiveView>,
    auth: BearerAuth,
    req: Request<hyper::body::Incoming>,
) -> Result<Response<Full<Bytes>>, Infallible> {
    if let Err(e) = auth.check_http(req.headers().get(hyper::header::AUTHORIZATION)) {
        app.metrics.request("live_view", e.code());
        return Ok(unauthorized("ata live view"));
    }
    if req.method() != hyper::Method::GET {
        return Ok(response(
            StatusCode::METHOD_NOT_ALLOWED,
            "text/plain; charset=utf-8",
            Bytes::from_static(b"only GET\n"),
        ));
    }
    let path = req.uri().path();
    Ok(match path {
        "/" | "/index.html" => response(
            StatusCode::OK,
            "text/html; charset=utf-8",
            Bytes::from_static(PAGE.as_bytes()),
        ),
        "/api/episodes" => {
            let mut body = view.json(|id| counters(&app, id));
            if let Ok((info, guidance)) = app.current() {
                body["backend"] = json!(info.name);
                body["guidance"] = json!(guidance.describe());
                body["guided_cameras"] = json!(guidance.cameras);
            }
            let text = serde_json::to_vec(&body).unwrap_or_default();
            response(StatusCode::OK, "application/json", Bytes::from(text))
        }
        p if p.starts_with("/api/episodes/") && p.ends_with(".png") => {
            let rest = &p["/api/episodes/".len()..p.len() - ".png".len()];
            let parts: Vec<&str> = rest.split('/').collect();
            match parts.as_slice() {
                [id, camera, kind] => {
                    // Encoding a large frame takes a few milliseconds: off the async workers.
                    let (id, camera, kind) = (id.to_string(), camera.to_string(), kind.to_string());
                    let v = Arc::clone(&view);
                    let png = tokio::task::spawn_blocking(move || v.png(&id, &camera, &kind))
                        .await
                        .ok()
                        .flatten();
                    match png {
                        Some(png) => response(StatusCode::OK, "image/png", Bytes::from(png)),
                        None => not_found("no such image (yet)\n"),
                    }
                }
                _ => not_found(
                    "use /api/episodes/{id}/{camera}/{frame|attention|action|guided}.png\n",
                ),
            }
        }
        _ => not_found("not found: try / or /api/episodes\n"),
    })
}

/// Binds `view_listen` (when set) and serves the live view until shutdown. Returns the bound
/// address.
pub(crate) async fn start_live_view(
    app: &Arc<App>,
    auth: BearerAuth,
    shutdown: watch::Receiver<bool>,
) -> anyhow::Result<Option<SocketAddr>> {
    let Some(addr) = app.config.view_addr()? else { return Ok(None) };
    let Some(view) = app.pipeline.live_view().cloned() else {
        anyhow::bail!("view_listen: the pipeline was built without a live view store");
    };
    if !addr.ip().is_loopback() && !auth.is_on() {
        tracing::warn!(%addr, "the live view shows camera frames without authentication: keep it on loopback or set auth_token_file");
    }
    let listener =
        TcpListener::bind(addr).await.with_context(|| format!("binding view_listen {addr}"))?;
    let bound = listener.local_addr()?;
    tracing::info!(addr = %bound, auth = auth.is_on(), "live view listening");
    let app = Arc::clone(app);
    let limits = ListenLimits::HTTP;
    let mut acceptor = Acceptor::new(listener, "live_view", limits);
    tokio::spawn(async move {
        let mut stop = shutdown;
        loop {
            let (stream, _) = tokio::select! {
                a = acceptor.accept() => a,
                _ = shutting_down(&mut stop) => return,
            };
            let (app, view, auth) = (Arc::clone(&app), Arc::clone(&view), auth.clone());
            tokio::spawn(async move {
                let service = service_fn(move |req| {
                    handle(Arc::clone(&app), Arc::clone(&view), auth.clone(), req)
                });
                let _ = http1(limits.first_bytes_within)
                    .serve_connection(TokioIo::new(stream), service)
                    .await;
            });
        }
    });
    Ok(Some(bound))
}
