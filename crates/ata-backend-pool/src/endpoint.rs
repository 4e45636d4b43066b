//! One endpoint of a pool: its backend, calls in flight, health and counters.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

use ata_backend_core::{Backend, BackendError};

/// A snapshot of one endpoint, for logs, tests and metrics.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EndpointStats {
    /// The endpoint's name (its address, as configured).
    pub name: String,
    /// Whether calls are routed to it (not ejected).
    pub healthy: bool,
    /// Calls in flight on it now.
    pub outstanding: usize,
    /// Calls sent to it (predict and attention attempts; health probes not counted).
    pub calls: u64,
    /// Attempts that failed with UNAVAILABLE or a deadline, plus failed health probes.
    pub failures: u64,
    /// Calls that moved on to another endpoint after this one failed or was overloaded.
    pub failovers: u64,
    /// How often it was ejected.
    pub ejections: u64,
    /// Why it was last ejected, while it is.
    pub last_error: Option<String>,
}

#[derive(Debug, Default)]
struct Health {
    /// When it was ejected; `None` while healthy.
    ejected_at: Option<Instant>,
    /// Failed calls in a row.
    consecutive_failures: u32,
    last_error: Option<String>,
}

/// An endpoint and its bookkeeping. Shared with health-probe tasks.
pub(crate) struct Endpoint {
    pub(crate) name: String,
    /// The discovery (index) and address it came from; `None` for a fixed endpoint.
    pub(crate) origin: Option<(usize, SocketAddr)>,
    pub(crate) backend: Arc<dyn Backend>,
    outstanding: AtomicUsize,
    health: Mutex<Health>,
    /// A health probe of this endpoint is running (probes never overlap).
    pub(crate) probing: AtomicBool,
    calls: AtomicU64,
    failures: AtomicU64,
    pub(crate) failovers: AtomicU64,
    ejections: AtomicU64,
}

/// Decrements the endpoint's in-flight count when the attempt ends or is cancelled.
pub(crate) struct InFlight<'a>(&'a Endpoint);

impl Drop for InFlight<'_> {
    fn drop(&mut self) {
        self.0.outstanding.fetch_sub(1, Ordering::AcqRel);
    }
}

impl Endpoint {
    pub(crate) fn new(
        name: String,
        backend: Arc<dyn Backend>,
        origin: Option<(usize, SocketAddr)>,
    ) -> Self {
        Self {
            name,
            origin,
            backend,
            outstanding: AtomicUsize::new(0),
            health: Mutex::new(Health::default()),
            probing: AtomicBool::new(false),
            calls: AtomicU64::new(0),
            failures: AtomicU64::new(0),
            failovers: AtomicU64::new(0),
            ejections: AtomicU64::new(0),
        }
    }

    fn health(&self) -> MutexGuard<'_, Health> {
        self.health.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Counts a call attempt in flight until the guard is dropped.
    pub(crate) fn begin(&self) -> InFlight<'_> {
        self.calls.fetch_add(1, Ordering::Relaxed);
        self.outstanding.fetch_add(1, Ordering::AcqRel);
        InFlight(self)
    }

    pub(crate) fn outstanding(&self) -> usize {
        self.outstanding.load(Ordering::Acquire)
    }

    /// `None` while healthy, else when it was ejected.
    pub(crate) fn ejected_at(&self) -> Option<Instant> {
        self.health().ejected_at
    }

    /// The endpoint answered (successfully or with an application error): it is reachable.
    pub(crate) fn answered(&self) {
        let mut h = self.health();
        h.consecutive_failures = 0;
        if h.ejected_at.take().is_some() {
            h.last_error = None;
            tracing::info!(endpoint = %self.name, "backend endpoint answers again: back in the pool");
        }
    }

    /// A call failed with UNAVAILABLE or a deadline; ejects after `eject_after` in a row.
    pub(crate) fn failed(&self, error: &BackendError, eject_after: u32) {
        self.failures.fetch_add(1, Ordering::Relaxed);
        let mut h = self.health();
        h.consecutive_failures = h.consecutive_failures.saturating_add(1);
        if h.consecutive_failures >= eject_after {
            self.eject_locked(&mut h, error.to_string());
        }
    }

    /// Ejects at once (a failed health probe, or a different model).
    pub(crate) fn eject(&self, reason: String) {
        let mut h = self.health();
        self.eject_locked(&mut h, reason);
    }

    /// Counts a failed health probe and ejects.
    pub(crate) fn probe_failed(&self, error: &BackendError) {
        self.failures.fetch_add(1, Ordering::Relaxed);
        self.eject(error.to_string());
    }

    fn eject_locked(&self, h: &mut Health, reason: String) {
        if h.ejected_at.is_none() {
            h.ejected_at = Some(Instant::now());
            self.ejections.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(endpoint = %self.name, %reason, "backend endpoint ejected from the pool");
        }
        h.last_error = Some(reason);
    }

    pub(crate) fn stats(&self) -> EndpointStats {
        let h = self.health();
        EndpointStats {
            name: self.name.clone(),
            healthy: h.ejected_at.is_none(),
            outstanding: self.outstanding(),
            calls: self.calls.load(Ordering::Relaxed),
            failures: self.failures.load(Ordering::Relaxed),
            failovers: self.failovers.load(Ordering::Relaxed),
            ejections: self.ejections.load(Ordering::Relaxed),
            last_error: h.last_error.clone(),
        }
    }
}
