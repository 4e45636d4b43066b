//! `ata-fault-run`: continuous closed-loop load through `ata serve` while its remote backend
//! (`ata mock-backend`) is killed and restarted; prints what every call got and exits 1 when a
//! check fails (see `ata_loadgen::faultrun`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use ata_loadgen::faultrun::{FaultRunConfig, fault_run};
use clap::Parser;

/// Kills and restarts a backend under load and checks the middleware survives it.
#[derive(Debug, Parser)]
#[command(name = "ata-fault-run", version)]
struct Cli {
    /// The `ata` binary (runs `ata serve` and `ata mock-backend`).
    #[arg(long, default_value = "target/release/ata")]
    ata: PathBuf,
    /// The backend command instead of `ATA mock-backend --listen {addr}` (space separated,
    /// `{addr}` = the backend's address).
    #[arg(long)]
    backend_cmd: Option<String>,
    /// The middleware command instead of `ATA serve --backend grpc://{backend} ...`.
    #[arg(long)]
    serve_cmd: Option<String>,
    /// Kill/restart cycles.
    #[arg(long, default_value_t = 100)]
    restarts: u32,
    /// Concurrent episodes.
    #[arg(long, default_value_t = 8)]
    episodes: usize,
    /// Deadline of every call, ms.
    #[arg(long, default_value_t = 500)]
    deadline_ms: u64,
    /// How long the backend stays dead, ms.
    #[arg(long, default_value_t = 150)]
    down_ms: u64,
    /// Load with the backend up after each resume, ms.
    #[arg(long, default_value_t = 250)]
    up_ms: u64,
    /// Where the middleware's log goes.
    #[arg(long)]
    serve_log: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

fn split(s: &str) -> Vec<String> {
    s.split_whitespace().map(str::to_string).collect()
}

#[tokio::main]
async fn main() -> ExitCode {
    let cli = Cli::parse();
    let ata = cli.ata.display().to_string();
    let backend = cli
        .backend_cmd
        .as_deref()
        .map(split)
        .unwrap_or_else(|| split(&format!("{ata} mock-backend --listen {{addr}}")));
    let serve = cli.serve_cmd.as_deref().map(split).unwrap_or_else(|| {
        split(&format!(
            "{ata} serve --backend grpc://{{backend}} --listen 127.0.0.1:0 \
             --metrics-listen 127.0.0.1:0"
        ))
    });
    let mut cfg = FaultRunConfig::new(backend, serve);
    cfg.restarts = cli.restarts;
    cfg.episodes = cli.episodes;
    cfg.deadline = Duration::from_millis(cli.deadline_ms);
    cfg.down = Duration::from_millis(cli.down_ms);
    cfg.up = Duration::from_millis(cli.up_ms);
    cfg.serve_log = cli.serve_log;
    match fault_run(cfg).await {
        Ok(report) => {
            if cli.json {
                match serde_json::to_string_pretty(&report) {
                    Ok(j) => println!("{j}"),
                    Err(e) => eprintln!("ata-fault-run: {e}"),
                }
            } else {
                print!("{report}");
            }
            if report.passed { ExitCode::SUCCESS } else { ExitCode::from(1) }
        }
        Err(e) => {
            eprintln!("ata-fault-run: error: {e:#}");
            ExitCode::from(2)
        }
    }
}
