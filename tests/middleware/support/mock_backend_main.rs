//! The mock policy backend as a standalone process, exactly as `ata mock-backend` runs it.

use std::process::ExitCode;

use clap::Parser;

/// Serves the deterministic mock policy as ata.v1.PolicyBackend.
#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: ata_server::MockBackendArgs,
}

fn main() -> ExitCode {
    match ata_server::mock_backend(Cli::parse().args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
