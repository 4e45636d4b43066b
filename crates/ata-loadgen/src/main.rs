//! `ata-loadgen`: drives concurrent episodes against a loopback ata middleware.

use clap::Parser;

#[tokio::main]
async fn main() -> std::process::ExitCode {
    match ata_loadgen::main_with_args(ata_loadgen::Args::parse()).await {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ata-loadgen: error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
