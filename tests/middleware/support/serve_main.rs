//! The middleware as a standalone process, exactly as `ata serve` runs it (the kill/restart
//! test drives it as a child process).

use std::process::ExitCode;

use clap::Parser;

/// Serves the ata middleware.
#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: ata_server::ServeArgs,
}

fn main() -> ExitCode {
    match ata_server::serve(Cli::parse().args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
