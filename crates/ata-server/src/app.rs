//! Shared server state: the backend's description, the default guidance, sessions, health.

use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use ata_backend_core::{BackendError, BackendInfo, CallContext};
use ata_backend_grpc::convert::info_to_proto;
use ata_proto::v1 as pb;
use tokio::sync::watch;
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

use crate::config::Config;
use crate::error::ServeError;
use crate::guidance::{Fixed, Guidance, Overrides};
use crate::metrics::Metrics;
use crate::pipeline::{Pipeline, StepOutput};
use crate::session::{Session, SessionStore};

#[derive(Clone)]
struct BackendState {
    info: Arc<BackendInfo>,
    default: Result<Arc<Guidance>, String>,
}

/// Everything the gRPC handlers share.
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
                _ = crate::run::shutting_down(&mut shutdown) => break,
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

    /// `Describe`.
    pub(crate) fn describe(&self) -> Result<pb::DescribeResponse, ServeError> {
        let (info, default) = self.current()?;
        Ok(pb::DescribeResponse {
            backend: Some(info_to_proto(&info)),
            default_guidance: Some(default.to_proto()),
            limits: Some(pb::Limits {
                max_pixels: self.config.max_pixels,
                max_episodes: self.config.max_episodes,
                episode_idle_ttl_s: self.config.episode_idle_ttl_s,
                max_message_bytes: self.config.max_message_bytes as u64,
            }),
            server_version: env!("CARGO_PKG_VERSION").to_string(),
        })
    }

    /// `StartEpisode`.
    pub(crate) fn start_episode(
        &self,
        r: &pb::StartEpisodeRequest,
    ) -> Result<Arc<Session>, ServeError> {
        let (info, default) = self.current()?;
        let guidance = with_overrides(default, r.overrides.as_ref(), &info)?;
        let session = self.sessions.start(guidance)?;
        self.metrics.episodes_open.set(self.sessions.len() as i64);
        tracing::info!(episode = %session.id, "episode started");
        Ok(session)
    }

    /// `EndEpisode`.
    pub(crate) fn end_episode(
        &self,
        episode_id: &str,
    ) -> Result<pb::EndEpisodeResponse, ServeError> {
        let session = self.sessions.end(episode_id)?;
        if let Some(view) = self.pipeline.live_view() {
            view.remove(episode_id);
        }
        self.metrics.episodes_open.set(self.sessions.len() as i64);
        let summary = session.summary();
        tracing::info!(episode = %episode_id, steps = summary.steps, guided = summary.guided_steps, "episode ended");
        Ok(pb::EndEpisodeResponse { summary: Some(summary.to_proto(episode_id)) })
    }

    /// `Act`: in `session` when given (streams), else by `r.episode_id` or stateless.
    pub(crate) async fn act(
        &self,
        r: pb::ActRequest,
        session: Option<&Arc<Session>>,
    ) -> Result<pb::ActResponse, ServeError> {
        let observation =
            r.observation.ok_or_else(|| ServeError::invalid("observation", "is required"))?;
        let (info, default) = self.current()?;
        let found;
        let session = match session {
            Some(s) => Some(s),
            None if r.episode_id.is_empty() => None,
            None => {
                found = self.sessions.get(&r.episode_id)?;
                Some(&found)
            }
        };
        let result = match session {
            None => {
                let step = r.step.ok_or_else(|| {
                    ServeError::invalid("step", "is required in stateless mode (empty episode_id)")
                })?;
                let guidance = with_overrides(default, r.overrides.as_ref(), &info)?;
                let context = CallContext { episode_id: String::new(), step };
                self.pipeline.run(&info, &guidance, context, observation).await
            }
            Some(s) => {
                if r.overrides.is_some() {
                    return Err(ServeError::invalid(
                        "overrides",
                        "only allowed in stateless mode; set them in StartEpisode",
                    ));
                }
                // Dropped unfinished if this future is cancelled: the step is given back.
                let claim = s.begin_step(r.step);
                let context = CallContext { episode_id: s.id.clone(), step: claim.step() };
                let result = self.pipeline.run(&info, &s.guidance, context, observation).await;
                claim.finish(result.as_ref().map(|o| &o.report).map_err(|_| ()));
                result
            }
        };
        if let Err(ServeError::Backend(BackendError::Unavailable(_))) = &result {
            self.backend_failed().await;
        }
        let StepOutput { actions, report } = result?;
        Ok(pb::ActResponse {
            actions: Some(ata_backend_grpc::convert::actions_to_proto(&actions)),
            guidance: Some(report.to_proto()),
            episode_id: session.map(|s| s.id.clone()).unwrap_or_default(),
        })
    }
}

/// The default guidance with a request's overrides applied (errors name `overrides.<field>`).
fn with_overrides(
    default: Arc<Guidance>,
    overrides: Option<&pb::GuidanceOverrides>,
    info: &BackendInfo,
) -> Result<Arc<Guidance>, ServeError> {
    match overrides {
        Some(o) => Ok(Arc::new(
            default
                .with(
                    &Overrides::try_from(o).map_err(|e| ServeError::from_field(e, "overrides"))?,
                    info,
                )
                .map_err(|e| ServeError::from_field(e, "overrides"))?,
        )),
        None => Ok(default),
    }
}
