//! Per-endpoint Prometheus metrics of a pool, read from [`BackendPool::stats`] at each scrape.

use std::sync::Arc;

use prometheus::core::{Collector, Desc};
use prometheus::proto::MetricFamily;
use prometheus::{IntCounterVec, IntGaugeVec, Opts};

use crate::BackendPool;

/// A Prometheus collector of a pool's endpoints, labelled `endpoint`:
/// `ata_backend_endpoint_up` (1 while routed to), `ata_backend_endpoint_in_flight`, and the
/// counters `ata_backend_endpoint_{calls,failures,failovers,ejections}_total`.
pub struct PoolCollector {
    pool: Arc<BackendPool>,
    up: IntGaugeVec,
    in_flight: IntGaugeVec,
    calls: IntCounterVec,
    failures: IntCounterVec,
    failovers: IntCounterVec,
    ejections: IntCounterVec,
}

impl PoolCollector {
    /// A collector for `pool`.
    pub fn new(pool: Arc<BackendPool>) -> Result<Self, prometheus::Error> {
        let gauge = |name: &str, help: &str| IntGaugeVec::new(Opts::new(name, help), &["endpoint"]);
        let counter =
            |name: &str, help: &str| IntCounterVec::new(Opts::new(name, help), &["endpoint"]);
        Ok(Self {
            pool,
            up: gauge("ata_backend_endpoint_up", "1 while the pool routes calls to the endpoint")?,
            in_flight: gauge("ata_backend_endpoint_in_flight", "Calls in flight on the endpoint")?,
            calls: counter("ata_backend_endpoint_calls_total", "Calls sent to the endpoint")?,
            failures: counter(
                "ata_backend_endpoint_failures_total",
                "Calls and health probes of the endpoint that failed (unavailable, deadline)",
            )?,
            failovers: counter(
                "ata_backend_endpoint_failovers_total",
                "Calls moved on to another endpoint after this one failed or was overloaded",
            )?,
            ejections: counter(
                "ata_backend_endpoint_ejections_total",
                "Times the endpoint was ejected from the pool",
            )?,
        })
    }

    fn vectors(&self) -> [&dyn Collector; 6] {
        [&self.up, &self.in_flight, &self.calls, &self.failures, &self.failovers, &self.ejections]
    }
}

impl Collector for PoolCollector {
    fn desc(&self) -> Vec<&Desc> {
        self.vectors().into_iter().flat_map(|c| c.desc()).collect()
    }

    fn collect(&self) -> Vec<MetricFamily> {
        // Rebuilt from the snapshot: endpoints that left the pool (DNS) drop out.
        self.up.reset();
        self.in_flight.reset();
        for c in [&self.calls, &self.failures, &self.failovers, &self.ejections] {
            c.reset();
        }
        for s in self.pool.stats() {
            let l = [s.name.as_str()];
            self.up.with_label_values(&l).set(i64::from(s.healthy));
            self.in_flight.with_label_values(&l).set(s.outstanding as i64);
            self.calls.with_label_values(&l).inc_by(s.calls);
            self.failures.with_label_values(&l).inc_by(s.failures);
            self.failovers.with_label_values(&l).inc_by(s.failovers);
            self.ejections.with_label_values(&l).inc_by(s.ejections);
        }
        self.vectors().into_iter().flat_map(|c| c.collect()).collect()
    }
}
