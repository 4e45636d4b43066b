//! The controller-facing `ata.v1.AtaService`: unary calls and the `Episode` stream.

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use ata_proto::v1 as pb;
use pb::ata_service_server::AtaService;
use pb::episode_request::Kind as In;
use pb::episode_response::Kind as Out;
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::app::App;
use crate::error::ServeError;
use crate::session::Session;

/// The tonic handler; cheap to clone.
#[derive(Clone)]
pub struct AtaServiceImpl {
    app: Arc<App>,
    in_flight: Arc<Semaphore>,
    max_in_flight: usize,
}

impl AtaServiceImpl {
    pub(crate) fn new(app: Arc<App>, max_in_flight: usize) -> Self {
        let max_in_flight = max_in_flight.clamp(1, Semaphore::MAX_PERMITS);
        Self { app, in_flight: Arc::new(Semaphore::new(max_in_flight)), max_in_flight }
    }

    /// A slot for one `Act`, or RESOURCE_EXHAUSTED at once when `max_in_flight` are running.
    fn admit(&self) -> Result<OwnedSemaphorePermit, ServeError> {
        Arc::clone(&self.in_flight).try_acquire_owned().map_err(|_| {
            ServeError::ResourceExhausted(format!(
                "max_in_flight: {} Act calls already in flight; retry later",
                self.max_in_flight
            ))
        })
    }

    fn finish<T>(
        &self,
        method: &str,
        result: Result<T, ServeError>,
    ) -> Result<Response<T>, Status> {
        match result {
            Ok(v) => {
                self.app.metrics.request(method, tonic::Code::Ok);
                Ok(Response::new(v))
            }
            Err(e) => {
                self.app.metrics.request(method, e.code());
                tracing::debug!(method, code = ?e.code(), error = %e, "call failed");
                Err(e.to_status())
            }
        }
    }
}

#[tonic::async_trait]
impl AtaService for AtaServiceImpl {
    async fn describe(
        &self,
        _request: Request<pb::DescribeRequest>,
    ) -> Result<Response<pb::DescribeResponse>, Status> {
        self.finish("Describe", self.app.describe())
    }

    async fn start_episode(
        &self,
        request: Request<pb::StartEpisodeRequest>,
    ) -> Result<Response<pb::StartEpisodeResponse>, Status> {
        let result = self.app.start_episode(request.get_ref()).map(|s| pb::StartEpisodeResponse {
            episode_id: s.id.clone(),
            guidance: Some(s.guidance.to_proto()),
        });
        self.finish("StartEpisode", result)
    }

    async fn act(
        &self,
        request: Request<pb::ActRequest>,
    ) -> Result<Response<pb::ActResponse>, Status> {
        let deadline = call_deadline(request.metadata());
        let r = request.into_inner();
        let episode = ata_backend_core::clip(&r.episode_id);
        let span = tracing::info_span!("act", %episode, step = ?r.step);
        let start = Instant::now();
        let result = match self.admit() {
            Ok(_permit) => bounded(deadline, self.app.act(r, None)).instrument(span.clone()).await,
            Err(e) => Err(e),
        };
        span.in_scope(|| {
            tracing::debug!(
                ok = result.is_ok(),
                total_us = start.elapsed().as_micros() as u64,
                "act"
            )
        });
        self.finish("Act", result)
    }

    type EpisodeStream = ReceiverStream<Result<pb::EpisodeResponse, Status>>;

    async fn episode(
        &self,
        request: Request<Streaming<pb::EpisodeRequest>>,
    ) -> Result<Response<Self::EpisodeStream>, Status> {
        let inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(4);
        let this = self.clone();
        let span = tracing::info_span!("episode_stream");
        tokio::spawn(async move { this.run_stream(inbound, tx).await }.instrument(span));
        self.app.metrics.request("Episode", tonic::Code::Ok);
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn end_episode(
        &self,
        request: Request<pb::EndEpisodeRequest>,
    ) -> Result<Response<pb::EndEpisodeResponse>, Status> {
        self.finish("EndEpisode", self.app.end_episode(&request.get_ref().episode_id))
    }
}

/// The instant a unary call must be answered by, from the caller's `grpc-timeout`, and the
/// timeout itself. The answer is due a little early (1/50 of the timeout, 1 to 10 ms): tonic
/// turns a call still running at the full timeout into CANCELLED "Timeout expired".
fn call_deadline(metadata: &tonic::metadata::MetadataMap) -> Option<(Instant, Duration)> {
    let value = metadata.get("grpc-timeout")?.to_str().ok()?;
    let timeout = ata_backend_grpc::deadline::parse_grpc_timeout(value)?;
    // Answered before tonic's own grpc-timeout fires (which would say CANCELLED), with room
    // for a loaded machine's scheduling delay: 5 % of the deadline, 1 to 25 ms.
    let margin = (timeout / 20).clamp(Duration::from_millis(1), Duration::from_millis(25));
    Some((Instant::now() + timeout.saturating_sub(margin.min(timeout / 2)), timeout))
}

/// Runs `call` within the caller's deadline: backend calls see it (remote ones send the time
/// left as their own `grpc-timeout`), and at the deadline the middleware stops waiting and
/// answers DEADLINE_EXCEEDED. Dropping `call` gives an episode's claimed step back.
async fn bounded<T>(
    deadline: Option<(Instant, Duration)>,
    call: impl Future<Output = Result<T, ServeError>>,
) -> Result<T, ServeError> {
    let Some((at, timeout)) = deadline else { return call.await };
    let scoped = ata_backend_grpc::deadline::scope(Some(at), call);
    match tokio::time::timeout_at(at.into(), scoped).await {
        Ok(result) => result,
        Err(_) => Err(ServeError::DeadlineExceeded(format!(
            "the caller's deadline of {} ms ran out before the backend answered; the step \
             was not consumed: retry it",
            timeout.as_millis()
        ))),
    }
}

type Tx = mpsc::Sender<Result<pb::EpisodeResponse, Status>>;

fn event(kind: Out) -> Result<pb::EpisodeResponse, Status> {
    Ok(pb::EpisodeResponse { kind: Some(kind) })
}

impl AtaServiceImpl {
    fn open(&self, start: &pb::StartEpisodeRequest) -> Result<(Arc<Session>, Out), ServeError> {
        let s = self.app.start_episode(start)?;
        let started = Out::Started(pb::StartEpisodeResponse {
            episode_id: s.id.clone(),
            guidance: Some(s.guidance.to_proto()),
        });
        Ok((s, started))
    }

    /// One episode over a stream: see `EpisodeRequest` in ata.proto for the protocol.
    async fn run_stream(&self, mut inbound: Streaming<pb::EpisodeRequest>, tx: Tx) {
        let mut shutdown = self.app.shutdown.clone();
        let mut session: Option<Arc<Session>> = None;
        loop {
            let message = tokio::select! {
                biased;
                _ = crate::run::shutting_down(&mut shutdown) => {
                    let _ = tx.send(Err(Status::unavailable(
                        "server shutting down: the episode stream is closed; start a new episode",
                    ))).await;
                    break;
                }
                m = inbound.message() => m,
            };
            let request = match message {
                Ok(Some(r)) => r,
                // Half-close ends the episode; a broken stream just stops.
                Ok(None) => {
                    if let Some(s) = session.take()
                        && let Ok(ended) = self.app.end_episode(&s.id)
                    {
                        let _ = tx.send(event(Out::Ended(ended))).await;
                    }
                    break;
                }
                Err(status) => {
                    tracing::debug!(%status, "episode stream broken by the client");
                    break;
                }
            };
            let step = match request.kind {
                Some(In::Start(start)) => {
                    if session.is_some() {
                        let e = ServeError::invalid("start", "only allowed as the first message");
                        let _ = tx.send(Err(e.to_status())).await;
                        break;
                    }
                    match self.open(&start) {
                        Ok((s, started)) => {
                            session = Some(s);
                            if tx.send(event(started)).await.is_err() {
                                break;
                            }
                        }
                        Err(e) => {
                            self.app.metrics.request("Episode.start", e.code());
                            let _ = tx.send(Err(e.to_status())).await;
                            break;
                        }
                    }
                    continue;
                }
                Some(In::Act(act)) => act,
                Some(In::End(_)) => {
                    if let Some(s) = session.take() {
                        match self.app.end_episode(&s.id) {
                            Ok(ended) => {
                                let _ = tx.send(event(Out::Ended(ended))).await;
                            }
                            Err(e) => {
                                let _ = tx.send(Err(e.to_status())).await;
                            }
                        }
                    }
                    break;
                }
                None => {
                    let e = ServeError::invalid("kind", "one of start, act, end is required");
                    let _ = tx.send(Err(e.to_status())).await;
                    break;
                }
            };
            if session.is_none() {
                match self.open(&pb::StartEpisodeRequest::default()) {
                    Ok((s, started)) => {
                        session = Some(s);
                        if tx.send(event(started)).await.is_err() {
                            break;
                        }
                    }
                    Err(e) => {
                        self.app.metrics.request("Episode.start", e.code());
                        let _ = tx.send(Err(e.to_status())).await;
                        break;
                    }
                }
            }
            let result = match self.admit() {
                Ok(_permit) => self.app.act(step, session.as_ref()).await,
                Err(e) => Err(e),
            };
            let reply = match result {
                Ok(r) => {
                    self.app.metrics.request("Episode.act", tonic::Code::Ok);
                    Out::Act(r)
                }
                Err(e) => {
                    self.app.metrics.request("Episode.act", e.code());
                    Out::Error(pb::StepError { code: e.code() as i32, message: e.message() })
                }
            };
            if tx.send(event(reply)).await.is_err() {
                break;
            }
        }
        if let Some(s) = session {
            let _ = self.app.end_episode(&s.id);
        }
    }
}
