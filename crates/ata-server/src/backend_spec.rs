//! `backend = ...`: which policy backend a URI names.

use std::path::PathBuf;

use anyhow::bail;

/// Which backend `backend = ...` names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BackendSpec {
    /// The built-in deterministic mock.
    Mock,
    /// A remote PolicyBackend at this URI.
    Grpc(String),
    /// A PolicyBackend on this host over ata's IPC protocol (`ipc:///path/to.sock`: the
    /// backend messages as frames on a Unix socket, no HTTP/2; `proto/ata/v1/IPC.md`).
    Ipc(String),
    /// An ONNX policy run in-process by ONNX Runtime.
    Onnx(PathBuf),
    /// Several endpoints of the same policy as one pool (`pool:URI,URI,...`): `mock`,
    /// remote (`grpc://`, `grpc+tls://`, `http(s)://`, `unix://`, `ipc://`) or `dns://`
    /// members, no nested pools.
    Pool(Vec<BackendSpec>),
    /// Every address a DNS name resolves to, each an endpoint of a pool, re-resolved at each
    /// health check (`dns://host:port`, over TLS `dns+tls://host:port`; e.g. a Kubernetes
    /// headless Service). Alone, it is a pool of its own.
    Dns {
        /// The name to resolve.
        host: String,
        /// The port of every address.
        port: u16,
        /// TLS, the certificate checked against `host`.
        tls: bool,
    },
}

impl BackendSpec {
    /// Parses `mock`, `grpc://host:port`, `http://host:port`, `grpc+tls://host:port`,
    /// `https://host:port`, `unix:///path/to.sock`, `ipc:///path/to.sock`, `onnx:PATH`.
    pub fn parse(text: &str) -> anyhow::Result<Self> {
        let t = text.trim();
        if t == "mock" {
            return Ok(Self::Mock);
        }
        if let Some(rest) = t.strip_prefix("grpc://") {
            return Ok(Self::Grpc(format!("http://{rest}")));
        }
        if let Some(rest) = t.strip_prefix("grpc+tls://") {
            return Ok(Self::Grpc(format!("https://{rest}")));
        }
        if t.starts_with("http://") || t.starts_with("https://") {
            return Ok(Self::Grpc(t.to_string()));
        }
        // A co-located policy server on a Unix-domain socket: `unix:///path/to.sock`.
        if let Some(path) = ata_backend_grpc::net::unix_path(t) {
            if path.as_os_str().is_empty() {
                bail!("backend: {t:?}: expected unix:///path/to.sock");
            }
            return Ok(Self::Grpc(t.to_string()));
        }
        if let Some(path) = ata_backend_ipc::ipc_path(t) {
            if path.as_os_str().is_empty() {
                bail!("backend: {t:?}: expected ipc:///path/to.sock");
            }
            return Ok(Self::Ipc(t.to_string()));
        }
        for (scheme, tls) in [("dns://", false), ("dns+tls://", true)] {
            if let Some(rest) = t.strip_prefix(scheme) {
                let bad = || anyhow::anyhow!("backend: {t:?}: expected {scheme}host:port");
                let (host, port) = rest.rsplit_once(':').ok_or_else(bad)?;
                let port: u16 = port.parse().map_err(|_| bad())?;
                if host.is_empty() || host.contains('/') || port == 0 {
                    return Err(bad());
                }
                return Ok(Self::Dns { host: host.to_string(), port, tls });
            }
        }
        if let Some(list) = t.strip_prefix("pool:") {
            return Self::pool(list.split(','), "backend");
        }
        if let Some(path) = t.strip_prefix("onnx:") {
            if path.is_empty() {
                bail!("backend: `onnx:` needs the model's path, e.g. onnx:policy.onnx");
            }
            return Ok(Self::Onnx(PathBuf::from(path)));
        }
        bail!(
            "backend: must be `mock`, `grpc://host:port`, `grpc+tls://host:port`, \
             `unix:///path/to.sock`, `ipc:///path/to.sock`, `dns://host:port`, \
             `pool:grpc://host:port,...` or `onnx:PATH`, got {t:?}"
        )
    }

    /// A pool of `members` (`key` names the setting in errors).
    pub fn pool<'a>(members: impl IntoIterator<Item = &'a str>, key: &str) -> anyhow::Result<Self> {
        let mut out = Vec::new();
        for (i, m) in members.into_iter().enumerate() {
            let m = m.trim();
            if m.is_empty() {
                bail!("{key}: pool member {i} is empty (members are comma-separated URIs)");
            }
            match Self::parse(m) {
                Ok(spec @ (Self::Grpc(_) | Self::Ipc(_) | Self::Mock | Self::Dns { .. })) => {
                    if out.contains(&spec) {
                        bail!("{key}: pool member {m:?} is listed twice");
                    }
                    out.push(spec)
                }
                Ok(_) => bail!(
                    "{key}: pool member {m:?} must be `mock`, a remote `grpc://host:port`, \
                     `ipc:///path` or `dns://host:port` (no `onnx:` or nested `pool:`)"
                ),
                Err(e) => bail!("{key}: pool member {i}: {e:#}"),
            }
        }
        if out.is_empty() {
            bail!("{key}: a pool needs at least one endpoint");
        }
        Ok(Self::Pool(out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schemes() {
        assert_eq!(
            BackendSpec::parse("grpc://h:1").unwrap(),
            BackendSpec::Grpc("http://h:1".into())
        );
        assert_eq!(
            BackendSpec::parse("grpc+tls://h:1").unwrap(),
            BackendSpec::Grpc("https://h:1".into())
        );
        assert_eq!(
            BackendSpec::parse("unix:///run/p.sock").unwrap(),
            BackendSpec::Grpc("unix:///run/p.sock".into())
        );
        assert!(BackendSpec::parse("unix:").unwrap_err().to_string().contains("unix:///"));
        assert_eq!(
            BackendSpec::parse("ipc:///run/p.sock").unwrap(),
            BackendSpec::Ipc("ipc:///run/p.sock".into())
        );
        assert!(BackendSpec::parse("ipc://").unwrap_err().to_string().contains("ipc:///"));
        assert_eq!(
            BackendSpec::parse("pool:ipc:///run/a.sock,grpc://b:1").unwrap(),
            BackendSpec::Pool(vec![
                BackendSpec::Ipc("ipc:///run/a.sock".into()),
                BackendSpec::Grpc("http://b:1".into())
            ])
        );
    }
}
