//! The server's state and its operations in domain types, shared by every transport: the
//! backend's description, the default guidance, episodes, health.

use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use ata_backend_core::{BackendError, BackendInfo, CallContext};
use tokio::sync::watch;
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

use crate::config::Config;
use crate::error::ServeError;
use crate::metrics::Metrics;
use crate::pipeline::{ObservationSource, Pipeline};
use crate::report::StepOutput;
use crate::session::{Session, SessionStore, Summary};
use crate::settings::{Fixed, Guidance, Overrides};
use crate::shutdown::shutting_down;

#[derive(Clone)]
struct BackendState {
    info: Arc<BackendInfo>,
    default: Result<Arc<Guidance>, String>,
}

/// Everything the transports share.
pub struct App {
    pub(crate) config: Config,
    pub(crate) pipeline: Pipeline,
    pub(crate) sessions: SessionStore,
    pub(crate) metrics: Arc<Metrics>,
    pub(crate) shutdown: watch::Receiver<bool>,
    health: HealthReporter,
    backend: RwLock<Option<BackendState>>,
    /// Why the latest health check failed (named in the UNAVAILABLE answered before the
    /// backend ever described itself, e.g. a missing `unix:` socket path).
    last_error: RwLock<Option<String>>,
    overrides: Overrides,
    fixed: Fixed,
}

/// Health-checked service names: the whole server and the controller-facing service.
pub const HEALTH_SERVICES: [&str; 2] = ["", ata_proto::ATA_SERVICE];

impl App {
    pub(crate) fn new(
        config: Config,
        pipeline: Pipeline,
        metrics: Arc<Metrics>,
        health: HealthReporter,
        shutdown: watch::Receiver<bool>,
    ) -> Self {
        let sessions = SessionStore::new(
            config.max_episodes as usize,
            Duration::from_secs(config.episode_idle_ttl_s),
        );
        Self {
            overrides: config.overrides(),
            fixed: config.fixed(),
            config,
            pipeline,
            sessions,
            metrics,
            shutdown,
            health,
            backend: RwLock::new(None),
            last_error: RwLock::new(None),
        }
    }

    fn state(&self) -> Option<BackendState> {
        self.backend.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// The backend's description and the default guidance, or why they are not available.
    pub(crate) fn current(&self) -> Result<(Arc<BackendInfo>, Arc<Guidance>), ServeError> {
        let Some(state) = self.state() else {
            let last = self.last_error.read().unwrap_or_else(|p| p.into_inner()).clone();
            return Err(ServeError::Unavailable(match last {
                Some(e) => format!("the backend has not answered Info yet; retry shortly ({e})"),
                None => "the backend has not answered Info yet; retry shortly".into(),
            }));
        };
        match state.default {
            Ok(g) => Ok((state.info, g)),
            Err(m) => Err(ServeError::FailedPrecondition(format!(
                "the configured guidance does not fit the backend: {m}"
            ))),
        }
    }

    /// Why the configured guidance does not fit the backend, once it has described itself.
    pub(crate) fn guidance_misfit(&self) -> Option<String> {
        let state = self.state()?;
        let m = state.default.err()?;
        Some(format!("the configured guidance does not fit the backend {:?}: {m}", state.info.name))
    }

    async fn set_health(&self, status: ServingStatus) {
        for name in HEALTH_SERVICES {
            self.health.set_service_status(name, status).await;
        }
    }

    /// Asks the backend for its description; updates the default guidance and health.
    /// Returns whether the backend answered.
    pub(crate) async fn refresh_backend(&self) -> bool {
        let timeout = Duration::from_millis(self.config.backend_timeout_ms);
        let answer = match tokio::time::timeout(timeout, self.pipeline.backend().info()).await {
            Ok(r) => r.and_then(|i| i.validate().map(|()| i)),
            Err(_) => {
                Err(BackendError::DeadlineExceeded(format!("Info: no answer in {timeout:?}")))
            }
        };
        *self.last_error.write().unwrap_or_else(|p| p.into_inner()) =
            answer.as_ref().err().map(ToString::to_string);
        match answer {
            Ok(info) => {
                let changed = self.state().is_none_or(|s| *s.info != info);
                if changed {
                    let default = Guidance::baseline(&self.fixed, &info)
                        .and_then(|b| b.with(&self.overrides, &info))
                        .map(Arc::new)
                        .map_err(|e| format!("guidance.{e}"));
                    match &default {
                        Ok(g) => tracing::info!(
                            backend = %info.name, layers = info.num_layers,
                            cameras = info.cameras.len(), guidance = ?g.schedule,
                            guided = ?g.cameras, "backend described"
                        ),
                        Err(m) => {
                            tracing::error!(%m, "configured guidance does not fit the backend")
                        }
                    }
                    *self.backend.write().unwrap_or_else(|p| p.into_inner()) =
                        Some(BackendState { info: Arc::new(info), default });
                }
                let ok = self.current().is_ok();
                self.metrics.backend_up.set(i64::from(ok));
                self.set_health(if ok {
                    ServingStatus::Serving
                } else {
                    ServingStatus::NotServing
                })
                .await;
                ok
            }
            Err(e) => {
                if self.metrics.backend_up.get() != 0 {
                    tracing::warn!(error = %e, "backend health check failed");
                }
                self.metrics.backend_up.set(0);
                self.set_health(ServingStatus::NotServing).await;
                false
            }
        }
    }

    /// Called when a call saw the backend unavailable: report NOT_SERVING until the next
    /// health check succeeds.
    pub(crate) async fn backend_failed(&self) {
        self.metrics.backend_up.set(0);
        self.set_health(ServingStatus::NotServing).await;
    }

    /// Health checks and idle eviction until shutdown.
    pub(crate) async fn background(self: Arc<Self>) {
        let mut shutdown = self.shutdown.clone();
        let health_every = Duration::from_millis(self.config.health_interval_ms.max(10));
        let ttl = self.sessions.ttl();
        let evict_every = (ttl / 4).clamp(Duration::from_millis(100), Duration::from_secs(30));
        let mut health = tokio::time::interval(health_every);
        let mut evict = tokio::time::interval(evict_every);
        health.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = shutting_down(&mut shutdown) => break,
                _ = health.tick() => { self.refresh_backend().await; }
                _ = evict.tick() => {
                    let n = self.sessions.evict_idle(Instant::now());
                    if n > 0 {
                        tracing::info!(evicted = n, "closed idle episodes");
                        self.metrics.episodes_evicted.inc_by(n as u64);
                    }
                    self.metrics.episodes_open.set(self.sessions.len() as i64);
                }
            }
        }
        self.set_health(ServingStatus::NotServing).await;
    }

    /// What `Describe` answers: the backend, the default guidance and the server's limits.
    pub(crate) fn describe(&self) -> Result<Description, ServeError> {
        let (info, guidance) = self.current()?;
        let c = &self.config;
        let limits = ServerLimits {
            max_pixels: c.max_pixels,
            max_episodes: c.max_episodes,
            episode_idle_ttl_s: c.episode_idle_ttl_s,
            max_message_bytes: c.max_message_bytes as u64,
        };
        Ok(Description { info, guidance, limits })
    }

    /// Opens an episode with the default guidance and `overrides` (errors name
    /// `overrides.<field>`).
    pub(crate) fn start_episode(
        &self,
        overrides: Option<&Overrides>,
    ) -> Result<Arc<Session>, ServeError> {
        let (info, default) = self.current()?;
        let guidance = with_overrides(default, overrides, &info)?;
        let session = self.sessions.start(guidance)?;
        self.metrics.episodes_open.set(self.sessions.len() as i64);
        tracing::info!(episode = %session.id, "episode started");
        Ok(session)
    }

    /// Closes an episode; its totals.
    pub(crate) fn end_episode(&self, episode_id: &str) -> Result<Summary, ServeError> {
        let session = self.sessions.end(episode_id)?;
        if let Some(view) = self.pipeline.live_view() {
            view.remove(episode_id);
        }
        self.metrics.episodes_open.set(self.sessions.len() as i64);
        let summary = session.summary();
        tracing::info!(episode = %episode_id, steps = summary.steps, guided = summary.guided_steps, "episode ended");
        Ok(summary)
    }

    /// One step: in the episode `call.episode` names, or stateless.
    pub(crate) async fn act(
        &self,
        call: ActCall<'_, impl ObservationSource>,
    ) -> Result<StepOutput, ServeError> {
        let (info, default) = self.current()?;
        let found;
        let session = match call.episode {
            Episode::Open(s) => Some(s),
            Episode::Stateless => None,
            Episode::Id(id) => {
                found = self.sessions.get(id)?;
                Some(&found)
            }
        };
        let result = match session {
            None => {
                let step = call.step.ok_or_else(|| {
                    ServeError::invalid("step", "is required in stateless mode (empty episode_id)")
                })?;
                let guidance = with_overrides(default, call.overrides.as_ref(), &info)?;
                let context = CallContext { episode_id: String::new(), step };
                self.pipeline.run(&info, &guidance, context, call.observation).await
            }
            Some(s) => {
                if call.overrides.is_some() {
                    return Err(ServeError::invalid(
                        "overrides",
                        "only allowed in stateless mode; set them in StartEpisode",
                    ));
                }
                // Dropped unfinished if this future is cancelled: the step is given back.
                let claim = s.begin_step(call.step);
                let context = CallContext { episode_id: s.id.clone(), step: claim.step() };
                let result = self.pipeline.run(&info, &s.guidance, context, call.observation).await;
                claim.finish(result.as_ref().map(|o| &o.report).map_err(|_| ()));
                result
            }
        };
        if let Err(ServeError::Backend(BackendError::Unavailable(_))) = &result {
            self.backend_failed().await;
        }
        result
    }
}

/// Which episode a step belongs to.
#[derive(Clone, Copy)]
pub(crate) enum Episode<'a> {
    /// No episode: the call gives its step (and may give overrides).
    Stateless,
    /// The open episode with this id.
    Id(&'a str),
    /// An episode the transport holds open (a stream, a websocket connection).
    Open(&'a Arc<Session>),
}

impl Episode<'_> {
    /// `Id(id)`, or `Stateless` for an empty id.
    pub(crate) fn by_id(id: &str) -> Episode<'_> {
        if id.is_empty() { Episode::Stateless } else { Episode::Id(id) }
    }
}

/// One step as a transport received it.
pub(crate) struct ActCall<'a, O> {
    /// Its episode.
    pub episode: Episode<'a>,
    /// The controller's step index, when it gives one.
    pub step: Option<u64>,
    /// Per-call overrides (stateless calls only).
    pub overrides: Option<Overrides>,
    /// The observation, decoded when the step runs.
    pub observation: O,
}

/// What `Describe` answers.
pub(crate) struct Description {
    /// The backend's description.
    pub info: Arc<BackendInfo>,
    /// The default guidance.
    pub guidance: Arc<Guidance>,
    /// The server's limits.
    pub limits: ServerLimits,
}

/// Limits a controller can plan around.
pub(crate) struct ServerLimits {
    /// Largest `width * height` per frame.
    pub max_pixels: u64,
    /// Most episodes open at once.
    pub max_episodes: u32,
    /// Idle episodes close after this many seconds.
    pub episode_idle_ttl_s: u64,
    /// Largest request message, bytes.
    pub max_message_bytes: u64,
}

/// The default guidance with a request's overrides applied (errors name `overrides.<field>`).
fn with_overrides(
    default: Arc<Guidance>,
    overrides: Option<&Overrides>,
    info: &BackendInfo,
) -> Result<Arc<Guidance>, ServeError> {
    match overrides {
        Some(o) => {
            Ok(Arc::new(default.with(o, info).map_err(|e| ServeError::from_field(e, "overrides"))?))
        }
        None => Ok(default),
    }
}
