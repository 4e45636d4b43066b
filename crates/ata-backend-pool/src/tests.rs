#![allow(clippy::unwrap_used)]

use std::sync::Arc;
use std::time::Duration;

use ata_backend_core::{
    Backend, BackendError, CallContext, CameraInput, Observation, PredictRequest, RgbImage,
};
use ata_backend_mock::{MockBackend, MockConfig, mock_actions};

use crate::{BackendPool, Balance, PoolOptions};

fn mocks(n: usize) -> Vec<Arc<MockBackend>> {
    (0..n).map(|_| Arc::new(MockBackend::new(MockConfig::default()))).collect()
}

fn pool(mocks: &[Arc<MockBackend>], options: PoolOptions) -> BackendPool {
    let endpoints = mocks
        .iter()
        .enumerate()
        .map(|(i, m)| (format!("mock-{i}"), Arc::clone(m) as Arc<dyn Backend>))
        .collect();
    BackendPool::new(endpoints, PoolOptions { backoff: Duration::from_millis(1), ..options })
        .unwrap()
}

fn observation(seed: u8) -> Observation {
    let data: Vec<u8> = (0..224u32 * 224 * 3).map(|i| (i as u8).wrapping_mul(seed)).collect();
    Observation {
        cameras: vec![CameraInput {
            name: "agentview".into(),
            image: RgbImage::new(224, 224, data).unwrap(),
            camera: None,
        }],
        instruction: "stack the blocks".into(),
        ..Observation::default()
    }
}

async fn predict(p: &BackendPool, seed: u8) -> Result<Vec<f32>, BackendError> {
    let obs = observation(seed);
    let context = CallContext { episode_id: String::new(), step: u64::from(seed) };
    p.predict(PredictRequest { observation: &obs, context: &context }).await.map(|c| c.values)
}

#[tokio::test]
async fn round_robin_spreads_calls_evenly() {
    let m = mocks(3);
    let p = pool(&m, PoolOptions { balance: Balance::RoundRobin, ..PoolOptions::default() });
    for seed in 0..9 {
        assert_eq!(predict(&p, seed).await.unwrap(), mock_actions(&observation(seed), 8, 7));
    }
    for mock in &m {
        assert_eq!(mock.control().predict_calls(), 3);
    }
    assert!(p.stats().iter().all(|s| s.healthy && s.calls == 3 && s.outstanding == 0));
}

#[tokio::test]
async fn least_outstanding_avoids_a_busy_endpoint() {
    let m = mocks(2);
    let p = Arc::new(pool(&m, PoolOptions::default()));
    // Hold endpoint 0's calls: the first call goes there (rotation start) and waits.
    m[0].control().hold();
    let held = {
        let p = Arc::clone(&p);
        tokio::spawn(async move { predict(&p, 1).await })
    };
    while m[0].control().in_flight() == 0 {
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    assert_eq!(p.stats()[0].outstanding, 1);
    // Every further call picks the idle endpoint 1, whatever the rotation says.
    for seed in 2..8 {
        predict(&p, seed).await.unwrap();
    }
    assert_eq!(m[1].control().predict_calls(), 6);
    m[0].control().release();
    held.await.unwrap().unwrap();
    assert_eq!(m[0].control().predict_calls(), 1);
    assert_eq!(p.stats()[0].outstanding, 0);
}

#[tokio::test]
async fn a_down_endpoint_is_failed_over_ejected_and_reinstated_by_the_health_probe() {
    let m = mocks(2);
    let p = pool(&m, PoolOptions { balance: Balance::RoundRobin, ..PoolOptions::default() });
    m[0].control().set_down(true);
    // Every call succeeds: the one routed to endpoint 0 fails over to 1.
    for seed in 0..6 {
        assert_eq!(predict(&p, seed).await.unwrap(), mock_actions(&observation(seed), 8, 7));
    }
    let s = p.stats();
    assert!(!s[0].healthy, "{s:?}");
    assert_eq!((s[0].ejections, s[0].failovers), (1, 1), "{s:?}");
    assert!(s[0].last_error.as_deref().unwrap().contains("down"), "{s:?}");
    // Ejected: after the failover it receives no more calls.
    assert_eq!(m[0].control().predict_calls(), 1);
    assert_eq!(m[1].control().predict_calls(), 6);
    // The health probe sees it still down, then back.
    assert!(p.info().await.is_ok(), "the pool answers while one endpoint does");
    assert!(!p.stats()[0].healthy);
    m[0].control().set_down(false);
    p.info().await.unwrap();
    assert!(p.stats()[0].healthy);
    for seed in 0..4 {
        predict(&p, seed).await.unwrap();
    }
    assert_eq!(m[0].control().predict_calls(), 3);
}

#[tokio::test]
async fn all_down_is_unavailable_naming_every_endpoint_after_the_retry_rounds() {
    let m = mocks(2);
    let p = pool(&m, PoolOptions { retries: 2, ..PoolOptions::default() });
    for mock in &m {
        mock.control().set_down(true);
    }
    let e = predict(&p, 0).await.unwrap_err();
    assert!(matches!(e, BackendError::Unavailable(_)), "{e}");
    let text = e.to_string();
    assert!(
        text.contains("mock-0") && text.contains("mock-1") && text.contains("Predict"),
        "{text}"
    );
    // 3 rounds over both endpoints (ejected ones are still the last resort).
    assert_eq!(m[0].control().predict_calls() + m[1].control().predict_calls(), 6);
    let e = p.info().await.unwrap_err();
    assert!(e.to_string().contains("no endpoint answered Info"), "{e}");
    // One comes back: the next call finds it even before a health probe.
    m[1].control().set_down(false);
    predict(&p, 1).await.unwrap();
}

#[tokio::test]
async fn input_errors_and_deadlines_are_not_failed_over() {
    let m = mocks(2);
    let p = pool(&m, PoolOptions { balance: Balance::RoundRobin, ..PoolOptions::default() });
    let invalid = BackendError::InvalidInput { field: "x".into(), reason: "bad".into() };
    m[0].control().fail_next_predict(1, invalid.clone());
    assert_eq!(predict(&p, 0).await.unwrap_err(), invalid);
    assert_eq!(m[1].control().predict_calls(), 0, "an answer is not failed over");
    assert!(p.stats()[0].healthy, "an input error does not eject");

    let late = BackendError::DeadlineExceeded("slow".into());
    m[1].control().fail_next_predict(1, late.clone());
    assert_eq!(predict(&p, 1).await.unwrap_err(), late);
    assert_eq!(m[0].control().predict_calls(), 1);
    assert!(!p.stats()[1].healthy, "a deadline counts toward ejection");
}

#[tokio::test]
async fn overloaded_endpoints_are_failed_over_without_ejection() {
    let m = mocks(2);
    let p = pool(
        &m,
        PoolOptions { balance: Balance::RoundRobin, retries: 0, ..PoolOptions::default() },
    );
    m[0].control().fail_next_predict(1, BackendError::Overloaded("queue full".into()));
    predict(&p, 0).await.unwrap();
    assert_eq!(m[1].control().predict_calls(), 1);
    assert!(p.stats()[0].healthy);
    for mock in &m {
        mock.control().fail_next_predict(1, BackendError::Overloaded("queue full".into()));
    }
    let e = predict(&p, 1).await.unwrap_err();
    assert!(matches!(e, BackendError::Overloaded(_)), "{e}");
}

#[tokio::test]
async fn eject_after_counts_failures_in_a_row() {
    let m = mocks(2);
    let p = pool(
        &m,
        PoolOptions { balance: Balance::RoundRobin, eject_after: 2, ..PoolOptions::default() },
    );
    let down = BackendError::Unavailable("reset".into());
    m[0].control().fail_next_predict(1, down.clone());
    predict(&p, 0).await.unwrap();
    predict(&p, 1).await.unwrap();
    predict(&p, 2).await.unwrap(); // endpoint 0 answers: the run is broken
    assert!(p.stats()[0].healthy);
    m[0].control().fail_next_predict(2, down);
    for seed in 3..7 {
        predict(&p, seed).await.unwrap();
    }
    assert!(!p.stats()[0].healthy);
}

#[tokio::test]
async fn an_endpoint_serving_another_policy_is_ejected() {
    let a = Arc::new(MockBackend::new(MockConfig::default()));
    let b = Arc::new(MockBackend::new(MockConfig { action_dim: 6, ..MockConfig::default() }));
    let p = BackendPool::new(
        vec![("a".into(), a as Arc<dyn Backend>), ("b".into(), b as Arc<dyn Backend>)],
        PoolOptions::default(),
    )
    .unwrap();
    assert_eq!(p.info().await.unwrap().action_dim, 7);
    let s = p.stats();
    assert!(s[0].healthy && !s[1].healthy, "{s:?}");
    assert!(s[1].last_error.as_deref().unwrap().contains("different policy"), "{s:?}");
}

#[tokio::test]
async fn a_hung_health_probe_times_out() {
    struct Hung;
    #[async_trait::async_trait]
    impl Backend for Hung {
        async fn info(&self) -> Result<ata_backend_core::BackendInfo, BackendError> {
            std::future::pending().await
        }
        async fn predict(
            &self,
            _: PredictRequest<'_>,
        ) -> Result<ata_backend_core::ActionChunk, BackendError> {
            std::future::pending().await
        }
        async fn attention(
            &self,
            _: ata_backend_core::AttentionRequest<'_>,
        ) -> Result<Vec<ata_backend_core::CameraAttention>, BackendError> {
            std::future::pending().await
        }
    }
    let ok = Arc::new(MockBackend::new(MockConfig::default()));
    let p = BackendPool::new(
        vec![("hung".into(), Arc::new(Hung) as Arc<dyn Backend>), ("ok".into(), ok)],
        PoolOptions { probe_timeout: Duration::from_millis(50), ..PoolOptions::default() },
    )
    .unwrap();
    p.info().await.unwrap();
    let s = p.stats();
    assert!(!s[0].healthy && s[1].healthy, "{s:?}");
    assert!(s[0].last_error.as_deref().unwrap().contains("health probe"), "{s:?}");
}

#[test]
fn bad_options_are_errors_naming_the_option() {
    let m: Arc<dyn Backend> = Arc::new(MockBackend::new(MockConfig::default()));
    let e = BackendPool::new(vec![], PoolOptions::default()).unwrap_err();
    assert!(e.to_string().contains("at least one endpoint"), "{e}");
    let e = BackendPool::new(
        vec![("a".into(), Arc::clone(&m))],
        PoolOptions { eject_after: 0, ..PoolOptions::default() },
    )
    .unwrap_err();
    assert!(e.to_string().contains("eject_after"), "{e}");
    let e = BackendPool::new(
        vec![("a".into(), Arc::clone(&m)), ("a".into(), m)],
        PoolOptions::default(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("listed twice"), "{e}");
    assert_eq!(Balance::parse("round-robin").unwrap(), Balance::RoundRobin);
    assert!(Balance::parse("random").unwrap_err().contains("least_outstanding"));
}

/// A resolver whose answer the test sets.
struct FakeResolver(std::sync::Mutex<Result<Vec<std::net::SocketAddr>, String>>);

#[async_trait::async_trait]
impl crate::Resolver for FakeResolver {
    async fn resolve(&self) -> Result<Vec<std::net::SocketAddr>, String> {
        self.0.lock().unwrap().clone()
    }
    fn target(&self) -> String {
        "dns://policy:50052".into()
    }
}

#[tokio::test]
async fn discovered_endpoints_follow_the_resolver() {
    use std::collections::HashMap;
    use std::net::SocketAddr;
    use std::sync::Mutex;

    let addr = |i: u8| SocketAddr::from(([10, 0, 0, i], 50052));
    let resolver = Arc::new(FakeResolver(Mutex::new(Ok(vec![addr(1), addr(2), addr(1)]))));
    let made: Arc<Mutex<HashMap<SocketAddr, Arc<MockBackend>>>> = Arc::default();
    let connect: crate::Connect = {
        let made = Arc::clone(&made);
        Arc::new(move |a| {
            let m = Arc::new(MockBackend::new(MockConfig::default()));
            made.lock().unwrap().insert(a, Arc::clone(&m));
            Ok(m as Arc<dyn Backend>)
        })
    };
    let p = BackendPool::with_discovery(
        vec![],
        vec![crate::Discovery { resolver: resolver.clone(), connect }],
        PoolOptions { balance: Balance::RoundRobin, ..PoolOptions::default() },
    )
    .unwrap();
    // Nothing resolved before the first health probe.
    let e = predict(&p, 0).await.unwrap_err();
    assert!(e.to_string().contains("no endpoint"), "{e}");
    p.info().await.unwrap();
    let names: Vec<String> = p.stats().into_iter().map(|s| s.name).collect();
    assert_eq!(
        names,
        ["dns://policy:50052 (10.0.0.1:50052)", "dns://policy:50052 (10.0.0.2:50052)"]
    );
    for seed in 0..4 {
        predict(&p, seed).await.unwrap();
    }
    let calls = |a| made.lock().unwrap()[&a].control().predict_calls();
    assert_eq!((calls(addr(1)), calls(addr(2))), (2, 2));

    // Pod 1 goes, pod 3 comes: the endpoint set follows; pod 2 keeps its counters.
    *resolver.0.lock().unwrap() = Ok(vec![addr(2), addr(3)]);
    p.info().await.unwrap();
    let stats = p.stats();
    assert_eq!(stats.len(), 2);
    assert!(stats[0].name.contains("10.0.0.2") && stats[0].calls == 2, "{stats:?}");
    assert!(stats[1].name.contains("10.0.0.3") && stats[1].calls == 0, "{stats:?}");
    for seed in 0..4 {
        predict(&p, seed).await.unwrap();
    }
    assert_eq!(calls(addr(1)), 2, "a vanished address gets no more calls");

    // A failed or empty resolution keeps the endpoints.
    *resolver.0.lock().unwrap() = Err("NXDOMAIN".into());
    p.info().await.unwrap();
    *resolver.0.lock().unwrap() = Ok(vec![]);
    p.info().await.unwrap();
    assert_eq!(p.stats().len(), 2);
}

#[tokio::test]
async fn dns_resolver_resolves_loopback() {
    use crate::Resolver;
    let r = crate::DnsResolver::new("localhost", 50052);
    let addrs = r.resolve().await.unwrap();
    assert!(addrs.iter().any(|a| a.ip().is_loopback() && a.port() == 50052), "{addrs:?}");
    assert_eq!(r.target(), "dns://localhost:50052");
}

/// Info takes `first` on the first call, then answers at once.
struct SlowFirstInfo {
    mock: MockBackend,
    first: Duration,
    calls: std::sync::atomic::AtomicU32,
}

#[async_trait::async_trait]
impl Backend for SlowFirstInfo {
    async fn info(&self) -> Result<ata_backend_core::BackendInfo, BackendError> {
        if self.calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst) == 0 {
            tokio::time::sleep(self.first).await;
        }
        self.mock.info().await
    }
    async fn predict(
        &self,
        r: PredictRequest<'_>,
    ) -> Result<ata_backend_core::ActionChunk, BackendError> {
        self.mock.predict(r).await
    }
    async fn attention(
        &self,
        r: ata_backend_core::AttentionRequest<'_>,
    ) -> Result<Vec<ata_backend_core::CameraAttention>, BackendError> {
        self.mock.attention(r).await
    }
}

#[tokio::test]
async fn a_probe_cut_short_does_not_block_later_probes() {
    let slow = SlowFirstInfo {
        mock: MockBackend::new(MockConfig::default()),
        first: Duration::from_secs(30),
        calls: Default::default(),
    };
    let p = BackendPool::new(
        vec![("slow".into(), Arc::new(slow) as Arc<dyn Backend>)],
        PoolOptions::default(),
    )
    .unwrap();
    // The caller gives up on `info()` (as the middleware's health check does at its
    // deadline) while the probe is still waiting: the probe task is aborted.
    assert!(tokio::time::timeout(Duration::from_millis(50), p.info()).await.is_err());
    // The abort lands at the task's next scheduling (health checks are spaced anyway).
    tokio::time::sleep(Duration::from_millis(10)).await;
    // The next health probe still runs (the aborted one cleared its flag) and answers.
    assert_eq!(p.info().await.unwrap().action_dim, 7);
}

#[tokio::test]
async fn per_endpoint_metrics() {
    use prometheus::core::Collector;
    let m = mocks(2);
    let p =
        Arc::new(pool(&m, PoolOptions { balance: Balance::RoundRobin, ..PoolOptions::default() }));
    m[0].control().set_down(true);
    for seed in 0..4 {
        predict(&p, seed).await.unwrap();
    }
    let collector = crate::PoolCollector::new(Arc::clone(&p)).unwrap();
    let registry = prometheus::Registry::new();
    registry.register(Box::new(collector)).unwrap();
    let mut out = Vec::new();
    prometheus::Encoder::encode(&prometheus::TextEncoder::new(), &registry.gather(), &mut out)
        .unwrap();
    let text = String::from_utf8(out).unwrap();
    for line in [
        "ata_backend_endpoint_up{endpoint=\"mock-0\"} 0",
        "ata_backend_endpoint_up{endpoint=\"mock-1\"} 1",
        "ata_backend_endpoint_calls_total{endpoint=\"mock-0\"} 1",
        "ata_backend_endpoint_calls_total{endpoint=\"mock-1\"} 4",
        "ata_backend_endpoint_failovers_total{endpoint=\"mock-0\"} 1",
        "ata_backend_endpoint_ejections_total{endpoint=\"mock-0\"} 1",
        "ata_backend_endpoint_in_flight{endpoint=\"mock-1\"} 0",
    ] {
        assert!(text.contains(line), "{line} missing from\n{text}");
    }
    assert_eq!(registry.gather().len(), 6);
    let c = crate::PoolCollector::new(p).unwrap();
    assert_eq!(c.desc().len(), 6);
}
