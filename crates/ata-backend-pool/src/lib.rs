//! A pool of policy backends behind one [`Backend`]: client-side load balancing, ejection of
//! failing endpoints with re-probing, and failover of calls.
//!
//! - **Balancing**: each call goes to the healthy endpoint with the fewest calls in flight
//!   ([`Balance::LeastOutstanding`], ties broken round-robin) or to the next one in turn
//!   ([`Balance::RoundRobin`]).
//! - **Ejection**: an endpoint whose calls fail with UNAVAILABLE or run past their deadline
//!   `eject_after` times in a row, or whose health probe fails, stops receiving calls.
//! - **Re-probing**: every [`Backend::info`] (the middleware's periodic health check) probes
//!   every endpoint concurrently; an ejected endpoint that answers is routed to again. An
//!   endpoint that describes a different model than the first answering endpoint (in
//!   configuration order) is ejected: all endpoints of a pool must serve the same policy.
//! - **Failover**: `Predict` and `Attention` are idempotent (a pure function of the
//!   observation), so a call answered UNAVAILABLE (endpoint down, connection refused or
//!   reset) or RESOURCE_EXHAUSTED (overloaded) is sent to the next endpoint; ejected
//!   endpoints are the last resort. A deadline is not failed over (the call's time is spent);
//!   input errors are answers and go back to the caller unchanged.
//! - **Discovery**: besides fixed endpoints, a [`Discovery`] (e.g. [`DnsResolver`] on a
//!   Kubernetes headless Service) is re-resolved at every health probe; each address it
//!   returns is an endpoint of its own, new addresses join and vanished ones leave.
//! - **Metrics**: [`PoolCollector`] exports each endpoint's state and counters to Prometheus.

mod discovery;
mod endpoint;
mod metrics;
#[cfg(test)]
mod tests;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, RwLock};
use std::time::Duration;

use ata_backend_core::{
    ActionChunk, AttentionRequest, Backend, BackendError, BackendInfo, CameraAttention,
    PredictRequest,
};

pub use discovery::{Connect, Discovery, DnsResolver, Resolver};
use endpoint::Endpoint;
pub use endpoint::EndpointStats;
pub use metrics::PoolCollector;

/// What an `async_trait` method returns.
type BoxFuture<'a, T> = std::pin::Pin<Box<dyn std::future::Future<Output = T> + Send + 'a>>;

/// How the pool picks the endpoint of a call.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Balance {
    /// The healthy endpoint with the fewest calls in flight; ties go round-robin.
    #[default]
    LeastOutstanding,
    /// The healthy endpoints in turn.
    RoundRobin,
}

impl Balance {
    /// Parses `least_outstanding` or `round_robin` (`-` works as `_`).
    pub fn parse(text: &str) -> Result<Self, String> {
        match text.trim().replace('-', "_").as_str() {
            "least_outstanding" => Ok(Self::LeastOutstanding),
            "round_robin" => Ok(Self::RoundRobin),
            other => Err(format!("must be `least_outstanding` or `round_robin`, got {other:?}")),
        }
    }
}

/// Tuning of a [`BackendPool`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PoolOptions {
    /// How calls are spread.
    pub balance: Balance,
    /// Failed calls in a row (UNAVAILABLE or deadline) that eject an endpoint (>= 1).
    pub eject_after: u32,
    /// Longest wait for one endpoint's health probe (`Info`).
    pub probe_timeout: Duration,
    /// Extra rounds over all endpoints when every one answered UNAVAILABLE or overloaded.
    pub retries: u32,
    /// Wait before the first extra round; doubled each round.
    pub backoff: Duration,
}

impl Default for PoolOptions {
    /// Least outstanding, eject after 1 failure, 2 s probes, 2 extra rounds from 20 ms.
    fn default() -> Self {
        Self {
            balance: Balance::LeastOutstanding,
            eject_after: 1,
            probe_timeout: Duration::from_secs(2),
            retries: 2,
            backoff: Duration::from_millis(20),
        }
    }
}

/// Several backends serving the same policy, used as one. See the crate documentation.
pub struct BackendPool {
    /// Fixed endpoints first (configuration order), then discovered ones.
    endpoints: RwLock<Vec<Arc<Endpoint>>>,
    discoveries: Vec<Discovery>,
    options: PoolOptions,
    cursor: AtomicUsize,
}

impl std::fmt::Debug for BackendPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let names: Vec<String> = self.snapshot().iter().map(|e| e.name.clone()).collect();
        f.debug_struct("BackendPool").field("endpoints", &names).finish_non_exhaustive()
    }
}

/// What one failed attempt tells the pool.
enum Outcome {
    /// Try the next endpoint.
    Failover(BackendError),
    /// Give this answer to the caller.
    Final(BackendError),
}

impl BackendPool {
    /// A pool over `endpoints` (name, backend), in configuration order. Errors name the
    /// offending option.
    pub fn new(
        endpoints: Vec<(String, Arc<dyn Backend>)>,
        options: PoolOptions,
    ) -> Result<Self, BackendError> {
        Self::with_discovery(endpoints, Vec::new(), options)
    }

    /// A pool over fixed `endpoints` plus the addresses `discoveries` find (resolved at every
    /// [`Backend::info`], the first time before any call is routed to them).
    pub fn with_discovery(
        endpoints: Vec<(String, Arc<dyn Backend>)>,
        discoveries: Vec<Discovery>,
        options: PoolOptions,
    ) -> Result<Self, BackendError> {
        let bad = |m: &str| Err(BackendError::Internal(format!("backend pool: {m}")));
        if endpoints.is_empty() && discoveries.is_empty() {
            return bad("needs at least one endpoint");
        }
        if options.eject_after == 0 {
            return bad("eject_after: must be >= 1");
        }
        if options.probe_timeout.is_zero() {
            return bad("probe_timeout: must be > 0");
        }
        for (i, (name, _)) in endpoints.iter().enumerate() {
            if endpoints[..i].iter().any(|(n, _)| n == name) {
                return Err(BackendError::Internal(format!(
                    "backend pool: endpoint {name:?} is listed twice"
                )));
            }
        }
        let endpoints =
            endpoints.into_iter().map(|(n, b)| Arc::new(Endpoint::new(n, b, None))).collect();
        Ok(Self {
            endpoints: RwLock::new(endpoints),
            discoveries,
            options,
            cursor: AtomicUsize::new(0),
        })
    }

    /// The options in use.
    pub fn options(&self) -> &PoolOptions {
        &self.options
    }

    /// A snapshot of every endpoint: fixed ones in configuration order, then discovered ones.
    pub fn stats(&self) -> Vec<EndpointStats> {
        self.snapshot().iter().map(|e| e.stats()).collect()
    }

    /// The endpoints now (a call keeps the list it started with).
    fn snapshot(&self) -> Vec<Arc<Endpoint>> {
        self.endpoints.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Indices into `endpoints` in the order a call tries them: healthy ones by the
    /// balancing policy, then ejected ones, longest ejected first.
    fn order(&self, endpoints: &[Arc<Endpoint>]) -> Vec<usize> {
        let n = endpoints.len();
        if n == 0 {
            return Vec::new();
        }
        let start = self.cursor.fetch_add(1, Ordering::Relaxed) % n;
        let rotation = |i: usize| (i + n - start) % n;
        let (mut healthy, mut ejected): (Vec<usize>, Vec<usize>) =
            (0..n).partition(|&i| endpoints[i].ejected_at().is_none());
        match self.options.balance {
            Balance::RoundRobin => healthy.sort_by_key(|&i| rotation(i)),
            Balance::LeastOutstanding => {
                healthy.sort_by_key(|&i| (endpoints[i].outstanding(), rotation(i)))
            }
        }
        ejected.sort_by_key(|&i| endpoints[i].ejected_at());
        healthy.extend(ejected);
        healthy
    }

    fn classify(&self, endpoint: &Endpoint, error: BackendError) -> Outcome {
        match error {
            BackendError::Unavailable(_) => {
                endpoint.failed(&error, self.options.eject_after);
                Outcome::Failover(error)
            }
            BackendError::Overloaded(_) => {
                endpoint.answered();
                Outcome::Failover(error)
            }
            BackendError::DeadlineExceeded(_) => {
                endpoint.failed(&error, self.options.eject_after);
                Outcome::Final(error)
            }
            other => {
                endpoint.answered();
                Outcome::Final(other)
            }
        }
    }

    /// Runs `f` on endpoints in [`Self::order`] until one answers or every round failed.
    async fn call<'a, T, F>(&self, method: &'static str, f: F) -> Result<T, BackendError>
    where
        F: Fn(Arc<dyn Backend>) -> BoxFuture<'a, Result<T, BackendError>>,
    {
        let mut round = 0u32;
        loop {
            let endpoints = self.snapshot();
            let mut errors: Vec<(String, BackendError)> = Vec::new();
            for i in self.order(&endpoints) {
                let endpoint = &endpoints[i];
                let result = {
                    let _in_flight = endpoint.begin();
                    f(Arc::clone(&endpoint.backend)).await
                };
                match result {
                    Ok(v) => {
                        endpoint.answered();
                        return Ok(v);
                    }
                    Err(e) => match self.classify(endpoint, e) {
                        Outcome::Final(e) => return Err(e),
                        Outcome::Failover(e) => {
                            endpoint.failovers.fetch_add(1, Ordering::Relaxed);
                            tracing::debug!(method, endpoint = %endpoint.name, error = %e, "failing over");
                            errors.push((endpoint.name.clone(), e));
                        }
                    },
                }
            }
            if round >= self.options.retries {
                return Err(exhausted(method, endpoints.len(), errors));
            }
            let factor = 1u32.checked_shl(round.min(16)).unwrap_or(u32::MAX);
            tokio::time::sleep(self.options.backoff.saturating_mul(factor)).await;
            round += 1;
        }
    }

    /// Probes every endpoint (at most one probe per endpoint at a time); `None` where a
    /// probe was already running.
    async fn probe_all(
        &self,
        endpoints: &[Arc<Endpoint>],
    ) -> Vec<Option<Result<BackendInfo, BackendError>>> {
        let timeout = self.options.probe_timeout;
        let mut tasks = tokio::task::JoinSet::new();
        for (i, endpoint) in endpoints.iter().enumerate() {
            if endpoint.probing.swap(true, Ordering::AcqRel) {
                continue;
            }
            // Clears the flag however the probe ends (also when `info()` is dropped mid-way
            // and the JoinSet aborts it).
            let guard = ProbeGuard(Arc::clone(endpoint));
            tasks.spawn(async move {
                let endpoint = &guard.0;
                let answer = match tokio::time::timeout(timeout, endpoint.backend.info()).await {
                    Ok(r) => r.and_then(|info| info.validate().map(|()| info)),
                    Err(_) => Err(BackendError::DeadlineExceeded(format!(
                        "health probe: no Info answer within {timeout:?}"
                    ))),
                };
                drop(guard);
                (i, answer)
            });
        }
        let mut answers: Vec<Option<Result<BackendInfo, BackendError>>> =
            vec![None; endpoints.len()];
        while let Some(joined) = tasks.join_next().await {
            match joined {
                Ok((i, answer)) => answers[i] = Some(answer),
                Err(e) => tracing::error!(error = %e, "backend pool health probe task failed"),
            }
        }
        answers
    }
}

/// Marks an endpoint's health probe finished when dropped.
struct ProbeGuard(Arc<Endpoint>);

impl Drop for ProbeGuard {
    fn drop(&mut self) {
        self.0.probing.store(false, Ordering::Release);
    }
}

/// The error after every endpoint failed: OVERLOADED if all were, else UNAVAILABLE.
fn exhausted(method: &str, total: usize, errors: Vec<(String, BackendError)>) -> BackendError {
    if total == 0 {
        return BackendError::Unavailable(format!(
            "{method}: the backend pool has no endpoint (discovery found no address yet)"
        ));
    }
    let all_overloaded = errors.iter().all(|(_, e)| matches!(e, BackendError::Overloaded(_)));
    let detail: Vec<String> = errors.iter().map(|(n, e)| format!("{n}: {e}")).collect();
    let message =
        format!("{method}: none of the {total} pool endpoint(s) answered ({})", detail.join("; "));
    if all_overloaded && !errors.is_empty() {
        BackendError::Overloaded(message)
    } else {
        BackendError::Unavailable(message)
    }
}

#[async_trait::async_trait]
impl Backend for BackendPool {
    /// Re-resolves discoveries, probes every endpoint; the answer of the first healthy one
    /// (fixed endpoints in configuration order, then discovered ones).
    async fn info(&self) -> Result<BackendInfo, BackendError> {
        self.discover().await;
        let endpoints = self.snapshot();
        let answers = self.probe_all(&endpoints).await;
        let mut reference: Option<(usize, BackendInfo)> = None;
        let mut errors = Vec::new();
        for (i, answer) in answers.into_iter().enumerate() {
            let endpoint = &endpoints[i];
            match answer {
                None => {}
                Some(Ok(info)) => match &reference {
                    None => {
                        endpoint.answered();
                        reference = Some((i, info));
                    }
                    Some((_, r)) if *r == info => endpoint.answered(),
                    Some((first, r)) => endpoint.eject(format!(
                        "describes a different policy ({} {}) than {} ({} {}); every endpoint \
                         of a pool must serve the same policy",
                        info.name, info.version, endpoints[*first].name, r.name, r.version
                    )),
                },
                Some(Err(e)) => {
                    endpoint.probe_failed(&e);
                    errors.push(format!("{}: {e}", endpoint.name));
                }
            }
        }
        match reference {
            Some((_, info)) => Ok(info),
            None if endpoints.is_empty() => Err(BackendError::Unavailable(
                "backend pool: discovery found no endpoint address".into(),
            )),
            None if errors.is_empty() => Err(BackendError::Unavailable(
                "backend pool: a health probe of every endpoint is still running".into(),
            )),
            None => Err(BackendError::Unavailable(format!(
                "backend pool: no endpoint answered Info ({})",
                errors.join("; ")
            ))),
        }
    }

    async fn predict(&self, request: PredictRequest<'_>) -> Result<ActionChunk, BackendError> {
        self.call("Predict", move |b| Box::pin(async move { b.predict(request).await })).await
    }

    async fn attention(
        &self,
        request: AttentionRequest<'_>,
    ) -> Result<Vec<CameraAttention>, BackendError> {
        self.call("Attention", move |b| Box::pin(async move { b.attention(request).await })).await
    }
}
