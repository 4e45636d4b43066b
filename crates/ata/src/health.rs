//! `ata health`: a `grpc.health.v1` probe for container health checks and exec probes.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

/// Checks a gRPC server's `grpc.health.v1` status: exit 0 when SERVING, 1 otherwise (not
/// serving, unreachable, no answer in time), 2 on bad arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct HealthArgs {
    /// The server, `host:port` (plaintext) or `https://host:port` (TLS).
    #[arg(long, env = "ATA_HEALTH_ADDR", default_value = "127.0.0.1:50051")]
    addr: String,
    /// Service to check: `""` (the whole server: SERVING while the backend answers),
    /// `ata.v1.AtaService`, or `liveness` (SERVING while the process serves).
    #[arg(long, default_value = "")]
    service: String,
    /// Give up after this many milliseconds.
    #[arg(long, default_value_t = 2000)]
    timeout_ms: u64,
    /// PEM CA bundle that signed the server's certificate (implies TLS).
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    /// Name checked against the server's certificate (default: the address's host).
    #[arg(long)]
    tls_domain: Option<String>,
}

/// Runs the probe and prints the status (or why there is none) on stderr.
pub fn run(args: HealthArgs) -> ExitCode {
    if args.timeout_ms == 0 {
        eprintln!("error: --timeout-ms: must be > 0");
        return ExitCode::from(2);
    }
    let runtime = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
    };
    let timeout = Duration::from_millis(args.timeout_ms);
    let result = runtime.block_on(async {
        match tokio::time::timeout(timeout, check(&args)).await {
            Ok(r) => r,
            Err(_) => Err(anyhow::anyhow!("no answer within {timeout:?}")),
        }
    });
    match result {
        Ok(ServingStatus::Serving) => {
            eprintln!("{}: SERVING", args.addr);
            ExitCode::SUCCESS
        }
        Ok(status) => {
            eprintln!("{}: {}", args.addr, status.as_str_name());
            ExitCode::FAILURE
        }
        Err(e) if e.is::<BadArgs>() => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
        Err(e) => {
            eprintln!("{}: unhealthy: {e:#}", args.addr);
            ExitCode::FAILURE
        }
    }
}

/// An argument error (exit status 2), as opposed to an unhealthy server (1).
#[derive(Debug)]
struct BadArgs(String);

impl std::fmt::Display for BadArgs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadArgs {}

async fn check(args: &HealthArgs) -> anyhow::Result<ServingStatus> {
    use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};
    let tls = args.tls_ca.is_some() || args.addr.starts_with("https://");
    let uri = match args.addr.split_once("://") {
        Some(("http" | "https", _)) => args.addr.clone(),
        Some((scheme, _)) => {
            return Err(
                BadArgs(format!("--addr: scheme must be http or https, got {scheme:?}")).into()
            );
        }
        None if tls => format!("https://{}", args.addr),
        None => format!("http://{}", args.addr),
    };
    let mut endpoint = Endpoint::from_shared(uri.clone())
        .map_err(|e| BadArgs(format!("--addr: {uri:?} is not a valid address: {e}")))?
        .connect_timeout(Duration::from_millis(args.timeout_ms));
    if tls {
        let mut config = ClientTlsConfig::new();
        if let Some(ca) = &args.tls_ca {
            let pem = std::fs::read(ca)
                .map_err(|e| BadArgs(format!("--tls-ca: reading {}: {e}", ca.display())))?;
            config = config.ca_certificate(Certificate::from_pem(pem));
        }
        if let Some(domain) = &args.tls_domain {
            config = config.domain_name(domain.clone());
        }
        endpoint = endpoint.tls_config(config).context("TLS configuration")?;
    }
    let channel = endpoint.connect().await.context("connecting")?;
    let answer = HealthClient::new(channel)
        .check(HealthCheckRequest { service: args.service.clone() })
        .await
        .map_err(|s| anyhow::anyhow!("{}: {}", s.code(), s.message()))?;
    Ok(ServingStatus::try_from(answer.into_inner().status).unwrap_or(ServingStatus::Unknown))
}
