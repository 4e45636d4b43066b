//! The controller-facing `ata.v1.AtaService` over gRPC: unary calls and the `Episode`
//! stream, converting `ata.v1` messages to the domain calls of [`App`] and back.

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

use crate::app::{ActCall, App, Episode};
use crate::error::ServeError;
use crate::session::Session;
use crate::shutdown::shutting_down;
use crate::transport::decode::Decoder;
use crate::transport::proto::{
    act_to_proto, description_to_proto, guidance_to_proto, overrides_from_proto, summary_to_proto,
};

/// The tonic handler; cheap to clone.
#[derive(Clone)]
pub struct AtaServiceImpl {
    app: Arc<App>,
    decoder: Arc<Decoder>,
    in_flight: Arc<Semaphore>,
    max_in_flight: usize,
}

impl AtaServiceImpl {
    pub(crate) fn new(app: Arc<App>, decoder: Arc<Decoder>, max_in_flight: usize) -> Self {
        let max_in_flight = max_in_flight.clamp(1, Semaphore::MAX_PERMITS);
        Self { app, decoder, in_flight: Arc::new(Semaphore::new(max_in_flight)), max_in_flight }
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
        self.app.metrics.count(method, &result);
        result.map(Response::new).map_err(|e| {
            tracing::debug!(method, code = ?e.code(), error = %e, "call failed");
            e.to_status()
        })
    }

    /// Opens an episode; its `Started` event.
    pub(crate) fn start(
        &self,
        r: &pb::StartEpisodeRequest,
    ) -> Result<(Arc<Session>, pb::StartEpisodeResponse), ServeError> {
        let overrides = overrides_from_proto(r.overrides.as_ref())?;
        let s = self.app.start_episode(overrides.as_ref())?;
        let started = pb::StartEpisodeResponse {
            episode_id: s.id.clone(),
            guidance: Some(guidance_to_proto(&s.guidance)),
        };
        Ok((s, started))
    }

    /// One `Act` (unary over gRPC or IPC, or a stream's step in `open`): admitted under
    /// `max_in_flight`, answered by `deadline`.
    pub(crate) async fn act_within(
        &self,
        r: pb::ActRequest,
        open: Option<&Arc<Session>>,
        deadline: Option<(Instant, Duration)>,
    ) -> Result<pb::ActResponse, ServeError> {
        let _permit = self.admit()?;
        bounded(deadline, self.act_once(r, open)).await
    }

    /// `Describe`'s reply.
    pub(crate) fn describe_reply(&self) -> Result<pb::DescribeResponse, ServeError> {
        self.app.describe().map(|d| description_to_proto(&d))
    }

    /// `EndEpisode`'s reply.
    pub(crate) fn end_reply(&self, id: &str) -> Result<pb::EndEpisodeResponse, ServeError> {
        self.app
            .end_episode(id)
            .map(|summary| pb::EndEpisodeResponse { summary: Some(summary_to_proto(&summary, id)) })
    }

    /// The app's metrics.
    pub(crate) fn metrics(&self) -> &crate::metrics::Metrics {
        &self.app.metrics
    }

    /// One admitted `Act`: the wire request to the app's domain call and back.
    async fn act_once(
        &self,
        r: pb::ActRequest,
        open: Option<&Arc<Session>>,
    ) -> Result<pb::ActResponse, ServeError> {
        let observation =
            r.observation.ok_or_else(|| ServeError::invalid("observation", "is required"))?;
        let overrides = overrides_from_proto(r.overrides.as_ref())?;
        let episode = match open {
            Some(s) => Episode::Open(s),
            None => Episode::by_id(&r.episode_id),
        };
        let call = ActCall {
            episode,
            step: r.step,
            overrides,
            observation: self.decoder.wire(observation),
        };
        let output = self.app.act(call).await?;
        let episode_id = open.map_or(r.episode_id.as_str(), |s| s.id.as_str());
        Ok(act_to_proto(&output, episode_id))
    }
}

#[tonic::async_trait]
impl AtaService for AtaServiceImpl {
    async fn describe(
        &self,
        _request: Request<pb::DescribeRequest>,
    ) -> Result<Response<pb::DescribeResponse>, Status> {
        self.finish("Describe", self.describe_reply())
    }

    async fn start_episode(
        &self,
        request: Request<pb::StartEpisodeRequest>,
    ) -> Result<Response<pb::StartEpisodeResponse>, Status> {
        self.finish("StartEpisode", self.start(request.get_ref()).map(|(_, started)| started))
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
        let result = self.act_within(r, None, deadline).instrument(span.clone()).await;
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
        self.finish("EndEpisode", self.end_reply(&request.get_ref().episode_id))
    }
}

/// The instant a unary call must be answered by, from the caller's `grpc-timeout`, and the
/// timeout itself. The answer is due a little early, by 1/20 of the timeout (1 to 25 ms, at
/// most half of it), leaving room for scheduling delay on a loaded CPU: tonic turns a call
/// still running at the full timeout into CANCELLED "Timeout expired".
fn call_deadline(metadata: &tonic::metadata::MetadataMap) -> Option<(Instant, Duration)> {
    let value = metadata.get("grpc-timeout")?.to_str().ok()?;
    Some(deadline_after(ata_backend_grpc::deadline::parse_grpc_timeout(value)?))
}

/// When a call with `timeout` must be answered (see [`call_deadline`]), and the timeout.
pub(crate) fn deadline_after(timeout: Duration) -> (Instant, Duration) {
    let margin = (timeout / 20).clamp(Duration::from_millis(1), Duration::from_millis(25));
    (Instant::now() + timeout.saturating_sub(margin.min(timeout / 2)), timeout)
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

/// What the stream does after one inbound message.
enum Next {
    /// Wait for the next message.
    Continue,
    /// End the stream.
    Stop,
}

impl AtaServiceImpl {
    /// Opens the stream's episode and sends `Started`; `None` when that failed (the error
    /// was sent) or the client is gone.
    async fn open_stream_episode(
        &self,
        start: &pb::StartEpisodeRequest,
        tx: &Tx,
    ) -> Option<Arc<Session>> {
        let result = self.start(start);
        if result.is_err() {
            self.app.metrics.count("Episode.start", &result);
        }
        match result {
            Ok((s, started)) => tx.send(event(Out::Started(started))).await.ok().map(|()| s),
            Err(e) => {
                let _ = tx.send(Err(e.to_status())).await;
                None
            }
        }
    }

    /// Ends the stream's episode and sends `Ended` (or the error).
    async fn end_stream_episode(&self, session: Option<Arc<Session>>, tx: &Tx) {
        let Some(s) = session else { return };
        let reply = match self.end_reply(&s.id) {
            Ok(ended) => event(Out::Ended(ended)),
            Err(e) => Err(e.to_status()),
        };
        let _ = tx.send(reply).await;
    }

    /// One episode over a stream: see `EpisodeRequest` in ata.proto for the protocol.
    async fn run_stream(&self, mut inbound: Streaming<pb::EpisodeRequest>, tx: Tx) {
        let mut shutdown = self.app.shutdown.clone();
        let mut session: Option<Arc<Session>> = None;
        loop {
            let message = tokio::select! {
                biased;
                _ = shutting_down(&mut shutdown) => {
                    let _ = tx.send(Err(Status::unavailable(
                        "server shutting down: the episode stream is closed; start a new episode",
                    ))).await;
                    break;
                }
                m = inbound.message() => m,
            };
            let next = match message {
                // Half-close ends the episode; a broken stream just stops.
                Ok(None) => {
                    if let Some(s) = session.take()
                        && let Ok(ended) = self.end_reply(&s.id)
                    {
                        let _ = tx.send(event(Out::Ended(ended))).await;
                    }
                    Next::Stop
                }
                Err(status) => {
                    tracing::debug!(%status, "episode stream broken by the client");
                    Next::Stop
                }
                Ok(Some(request)) => self.stream_message(request, &mut session, &tx).await,
            };
            if let Next::Stop = next {
                break;
            }
        }
        if let Some(s) = session {
            let _ = self.app.end_episode(&s.id);
        }
    }

    /// Handles one inbound stream message.
    async fn stream_message(
        &self,
        request: pb::EpisodeRequest,
        session: &mut Option<Arc<Session>>,
        tx: &Tx,
    ) -> Next {
        let act = match request.kind {
            Some(In::Start(start)) => {
                if session.is_some() {
                    let e = ServeError::invalid("start", "only allowed as the first message");
                    let _ = tx.send(Err(e.to_status())).await;
                    return Next::Stop;
                }
                *session = self.open_stream_episode(&start, tx).await;
                return if session.is_some() { Next::Continue } else { Next::Stop };
            }
            Some(In::Act(act)) => act,
            Some(In::End(_)) => {
                self.end_stream_episode(session.take(), tx).await;
                return Next::Stop;
            }
            None => {
                let e = ServeError::invalid("kind", "one of start, act, end is required");
                let _ = tx.send(Err(e.to_status())).await;
                return Next::Stop;
            }
        };
        if session.is_none() {
            *session = self.open_stream_episode(&pb::StartEpisodeRequest::default(), tx).await;
        }
        let Some(s) = session.as_ref() else { return Next::Stop };
        let result = self.act_within(act, Some(s), None).await;
        self.app.metrics.count("Episode.act", &result);
        let reply = match result {
            Ok(r) => Out::Act(r),
            Err(e) => Out::Error(pb::StepError { code: e.code() as i32, message: e.message() }),
        };
        if tx.send(event(reply)).await.is_err() { Next::Stop } else { Next::Continue }
    }
}
