//! `ata`: ATA guidance from the command line, and the inference middleware server.

mod health;
mod mask;
mod scene;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

// Frames and masks are large, short-lived buffers: mimalloc recycles them instead of returning
// them to the kernel and page-faulting them back on the next call.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// ATtention-guided and Action-guided inference for robot policies.
#[derive(Parser)]
#[command(name = "ata", version, about)]
struct Cli {
    /// Guidance kernels to run on: avx512, avx2 or baseline (default: the fastest this CPU
    /// supports). For benchmarks and for ruling a kernel out; every path gives the same
    /// results within the documented rounding bound.
    #[arg(long, global = true, env = "ATA_KERNEL_PATH", value_name = "PATH")]
    kernel_path: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Apply one guidance mask to an image file.
    #[command(subcommand)]
    Mask(mask::MaskCommand),
    /// Run the inference middleware (gRPC) in front of a policy backend.
    Serve(Box<ata_server::ServeArgs>),
    /// Serve the deterministic mock policy as a standalone ata.v1.PolicyBackend.
    MockBackend(ata_server::MockBackendArgs),
    /// Check a gRPC server's grpc.health.v1 status (exit 0 SERVING, 1 not): container probes.
    Health(health::HealthArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Some(name) = &cli.kernel_path {
        let chosen = ata_guidance::KernelPath::from_name(name)
            .and_then(ata_guidance::KernelPath::set_current);
        if let Err(e) = chosen {
            eprintln!("error: --kernel-path: {e}");
            return ExitCode::from(2);
        }
    }
    match cli.command {
        Command::Mask(cmd) => mask::run(cmd),
        Command::Serve(args) => exit_code(ata_server::serve(*args)),
        Command::MockBackend(args) => exit_code(ata_server::mock_backend(args)),
        Command::Health(args) => health::run(args),
    }
}

/// Prints a failed server's error chain and turns it into exit status 1.
fn exit_code<E: std::fmt::Display>(result: Result<(), E>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
