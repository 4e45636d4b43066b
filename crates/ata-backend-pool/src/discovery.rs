//! Endpoints found by name resolution: each address a [`Resolver`] returns is an endpoint of
//! its own, re-resolved at every health probe.

use std::collections::BTreeSet;
use std::net::SocketAddr;
use std::sync::Arc;

use ata_backend_core::{Backend, BackendError};

use crate::BackendPool;
use crate::endpoint::Endpoint;

/// Where a discovery's addresses come from.
#[async_trait::async_trait]
pub trait Resolver: Send + Sync {
    /// The addresses now. An error or an empty answer keeps the current endpoints (their
    /// health probes decide about them).
    async fn resolve(&self) -> Result<Vec<SocketAddr>, String>;

    /// What is resolved, for logs and endpoint names (e.g. `dns://ata-policy:50052`).
    fn target(&self) -> String;
}

/// Every A/AAAA record of a DNS name: on Kubernetes, a headless Service resolves to the
/// address of each ready pod.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DnsResolver {
    host: String,
    port: u16,
}

impl DnsResolver {
    /// Resolves `host`, each address with `port`.
    pub fn new(host: impl Into<String>, port: u16) -> Self {
        Self { host: host.into(), port }
    }
}

#[async_trait::async_trait]
impl Resolver for DnsResolver {
    async fn resolve(&self) -> Result<Vec<SocketAddr>, String> {
        tokio::net::lookup_host((self.host.as_str(), self.port))
            .await
            .map(|addrs| addrs.collect())
            .map_err(|e| format!("resolving {}: {e}", self.host))
    }

    fn target(&self) -> String {
        format!("dns://{}:{}", self.host, self.port)
    }
}

/// Builds the backend of one resolved address (e.g. a gRPC client to `http://ADDR`).
pub type Connect = Arc<dyn Fn(SocketAddr) -> Result<Arc<dyn Backend>, BackendError> + Send + Sync>;

/// A source of endpoints: a resolver and how to reach each address it returns.
#[derive(Clone)]
pub struct Discovery {
    /// Where the addresses come from.
    pub resolver: Arc<dyn Resolver>,
    /// How to reach one address.
    pub connect: Connect,
}

impl std::fmt::Debug for Discovery {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Discovery").field("target", &self.resolver.target()).finish()
    }
}

impl BackendPool {
    /// Re-resolves every discovery: new addresses become endpoints, vanished ones leave
    /// (calls in flight on them finish).
    pub(crate) async fn discover(&self) {
        for (d, discovery) in self.discoveries.iter().enumerate() {
            let target = discovery.resolver.target();
            let timeout = self.options.probe_timeout;
            let found: BTreeSet<SocketAddr> = match tokio::time::timeout(
                timeout,
                discovery.resolver.resolve(),
            )
            .await
            {
                Ok(Ok(addrs)) if !addrs.is_empty() => addrs.into_iter().collect(),
                Ok(Ok(_)) => {
                    tracing::warn!(%target, "backend discovery found no address; keeping the current endpoints");
                    continue;
                }
                Ok(Err(e)) => {
                    tracing::warn!(%target, error = %e, "backend discovery failed; keeping the current endpoints");
                    continue;
                }
                Err(_) => {
                    tracing::warn!(%target, ?timeout, "backend discovery timed out; keeping the current endpoints");
                    continue;
                }
            };
            let current: BTreeSet<SocketAddr> = self
                .snapshot()
                .iter()
                .filter_map(|e| e.origin.filter(|(o, _)| *o == d).map(|(_, a)| a))
                .collect();
            let removed: BTreeSet<SocketAddr> = current.difference(&found).copied().collect();
            let mut added = Vec::new();
            for &addr in found.difference(&current) {
                match (discovery.connect)(addr) {
                    Ok(backend) => added.push(Arc::new(Endpoint::new(
                        format!("{target} ({addr})"),
                        backend,
                        Some((d, addr)),
                    ))),
                    Err(e) => {
                        tracing::error!(%target, %addr, error = %e, "cannot use a discovered backend address")
                    }
                }
            }
            if removed.is_empty() && added.is_empty() {
                continue;
            }
            tracing::info!(
                %target,
                added = ?added.iter().filter_map(|e| e.origin.map(|(_, a)| a)).collect::<Vec<_>>(),
                removed = ?removed,
                "backend pool endpoints changed"
            );
            let mut endpoints = self.endpoints.write().unwrap_or_else(|p| p.into_inner());
            endpoints
                .retain(|e| !matches!(e.origin, Some((o, a)) if o == d && removed.contains(&a)));
            endpoints.extend(added);
        }
    }
}
