//! The ata middleware: a gRPC server that applies ATA guidance between a robot controller and a policy backend.
//!
//! Entry points: [`serve`] (`ata serve`), [`mock_backend`] (`ata mock-backend`), and
//! [`start`] to embed the server (tests, benchmarks).

mod app;
pub mod auth;
mod backend_spec;
pub mod config;
pub mod cpu_latency;
pub mod error;
pub mod live_view;
pub mod metrics;
pub mod pipeline;
pub mod report;
mod run;
pub mod session;
pub mod settings;
mod shutdown;
mod transport;

pub use config::{Config, ServeArgs};
pub use error::ServeError;
pub use run::{
    MockBackendArgs, RunningServer, backend_from_config, init_tracing, mock_backend, serve,
    server_runtime, start,
};
pub use shutdown::shutdown_signal;
