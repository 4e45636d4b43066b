//! Embedded ONNX Runtime policy backend: an exported VLA policy served inside the middleware.
#![doc = include_str!("../README.md")]

mod contract;
mod encode;
mod error;
mod pool;
mod runner;
mod runtime;
mod state;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use ata_backend_core::{
    ActionChunk, AttentionRequest, Backend, BackendError, BackendInfo, CameraAttention, CameraSpec,
    PredictRequest, TokenLayout,
};
use ort::session::Session;

pub use contract::{
    ACTIONS_OUTPUT, ATTENTION_OUTPUT, AttentionContract, CONTRACT_VERSION, CameraContract,
    Contract, ElementType, IMAGE_INPUT_PREFIX, INSTRUCTION_INPUT, ImageLayout, InstructionEncoding,
    STATE_INPUT, TensorInfo,
};
pub use encode::{Feed, FeedData};
pub use error::{ContractError, LoadError};
pub use runtime::{
    LibrarySearch, LibrarySource, ORT_LIBRARY_ENV, ORT_VERSION, find_library, ort_environment,
};
pub use state::{StateItem, StateLayout};

use crate::pool::{Answer, Pool, Task};
use crate::runner::{ProbeTask, Runner};

/// Most inference threads (sessions) one backend may start.
pub const MAX_WORKERS: usize = 64;
/// Longest queue of waiting calls.
pub const MAX_QUEUE_DEPTH: usize = 65_536;

/// How an [`OnnxBackend`] loads and runs its model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OnnxOptions {
    /// The ONNX Runtime library (`libonnxruntime.so.1.23.2`). `None`: `ORT_DYLIB_PATH`, then
    /// the onnxruntime wheel of `$VIRTUAL_ENV` or of a `.venv` above the working directory or
    /// the executable (see [`find_library`]).
    pub library_path: Option<PathBuf>,
    /// Inference threads, each with its own session (`1..=64`). One thread runs one call at
    /// a time; ONNX Runtime parallelises inside a call with `intra_threads`.
    pub workers: usize,
    /// Calls that may wait for a free inference thread (`1..=65536`); beyond that calls fail
    /// at once with `Overloaded`.
    pub queue_depth: usize,
    /// ONNX Runtime intra-op threads per session; 0 = the machine's cores divided by
    /// `workers` (at least 1).
    pub intra_threads: usize,
    /// Let ONNX Runtime's intra-op threads spin between calls (lower latency when
    /// `intra_threads > 1`, but they burn CPU that tokio and the guidance kernels share).
    pub spinning: bool,
    /// Run each session once on all-zero inputs at load, checking the real output shapes.
    pub warm_up: bool,
    /// Longest wait for one call, queueing included (> 0); then `DeadlineExceeded`.
    pub timeout: Duration,
}

impl Default for OnnxOptions {
    /// Library found by search, 1 inference thread, queue of 32, automatic intra-op threads
    /// without spinning, warm-up on, 5 s timeout (the middleware's `backend_timeout_ms`).
    fn default() -> Self {
        Self {
            library_path: None,
            workers: 1,
            queue_depth: 32,
            intra_threads: 0,
            spinning: false,
            warm_up: true,
            timeout: Duration::from_secs(5),
        }
    }
}

impl OnnxOptions {
    fn validate(&self) -> Result<(), LoadError> {
        if !(1..=MAX_WORKERS).contains(&self.workers) {
            return Err(LoadError::Option {
                option: "workers",
                reason: format!("must be in 1..={MAX_WORKERS}, got {}", self.workers),
            });
        }
        if !(1..=MAX_QUEUE_DEPTH).contains(&self.queue_depth) {
            return Err(LoadError::Option {
                option: "queue_depth",
                reason: format!("must be in 1..={MAX_QUEUE_DEPTH}, got {}", self.queue_depth),
            });
        }
        if self.timeout.is_zero() {
            return Err(LoadError::Option { option: "timeout", reason: "must be > 0".into() });
        }
        Ok(())
    }

    /// The intra-op threads each session gets (`intra_threads`, or cores / workers).
    pub fn threads_per_session(&self) -> usize {
        if self.intra_threads > 0 {
            return self.intra_threads;
        }
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        (cores / self.workers).max(1)
    }
}

/// A policy exported to ONNX (following the ata ONNX contract), run in-process by ONNX
/// Runtime on dedicated threads. Cheap to share behind an `Arc`; safe to call concurrently
/// from any number of episodes (calls queue for the inference threads).
pub struct OnnxBackend {
    info: BackendInfo,
    contract: Arc<Contract>,
    path: PathBuf,
    pool: Pool,
}

impl std::fmt::Debug for OnnxBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxBackend")
            .field("path", &self.path)
            .field("name", &self.info.name)
            .finish_non_exhaustive()
    }
}

impl OnnxBackend {
    /// Loads the model at `path`: finds and loads ONNX Runtime (once per process), reads the
    /// file, checks inputs, outputs and metadata against the contract, warms each session
    /// up and starts the inference threads. Blocking (file I/O, graph optimisation): call it
    /// at start-up or from a blocking context. Every failure is a [`LoadError`] naming what
    /// to fix.
    pub fn load(path: impl AsRef<Path>, options: &OnnxOptions) -> Result<Self, LoadError> {
        let path = path.as_ref().to_path_buf();
        options.validate()?;
        let bytes = std::fs::read(&path).map_err(|e| LoadError::ModelFile {
            path: path.clone(),
            reason: match e.kind() {
                std::io::ErrorKind::NotFound => "does not exist".into(),
                _ => format!("cannot be read: {e}"),
            },
        })?;
        let environment = runtime::ort_environment(&LibrarySearch::from_process(
            options.library_path.as_deref(),
        ))?;
        let runtime_error = |what: &str, e: &dyn std::fmt::Display| LoadError::Runtime {
            path: path.clone(),
            reason: format!("{what}: {e}"),
        };
        let threads = options.threads_per_session();
        let open = || -> Result<Session, LoadError> {
            let builder =
                Session::builder(environment).map_err(|e| runtime_error("session options", &e))?;
            let builder = builder
                .with_intra_threads(threads)
                .map_err(|e| runtime_error("intra_threads", &e))?;
            let mut builder = builder
                .with_intra_op_spinning(options.spinning)
                .map_err(|e| runtime_error("spinning", &e))?;
            builder.commit_from_memory(&bytes).map_err(|e| runtime_error("loading the model", &e))
        };
        let first = open()?;
        let metadata = {
            let meta = first.metadata().map_err(|e| runtime_error("reading metadata_props", &e))?;
            let keys =
                meta.custom_keys().map_err(|e| runtime_error("reading metadata_props", &e))?;
            keys.into_iter().filter_map(|k| meta.custom(&k).map(|v| (k, v))).collect()
        };
        let contract = Contract::from_signature(
            &metadata,
            &runner::signature(first.inputs()),
            &runner::signature(first.outputs()),
        )
        .map_err(|e| e.at(&path))?;
        for w in &contract.warnings {
            tracing::warn!(model = %path.display(), "{w}");
        }
        let contract = Arc::new(contract);
        let mut sessions = vec![first];
        for _ in 1..options.workers {
            sessions.push(open()?);
        }
        let mut runners = Vec::with_capacity(sessions.len());
        for session in sessions {
            let mut runner = Runner::new(session, Arc::clone(&contract))
                .map_err(|e| runtime_error("run options", &e))?;
            if options.warm_up {
                runner
                    .warm_up()
                    .map_err(|e| LoadError::Runtime { path: path.clone(), reason: e })?;
            }
            runners.push(runner);
        }
        let info = backend_info(&contract, &path);
        info.validate()
            .map_err(|e| LoadError::Runtime { path: path.clone(), reason: e.to_string() })?;
        let pool = Pool::start(runners, options.queue_depth, options.timeout)
            .map_err(|e| LoadError::Runtime { path: path.clone(), reason: e })?;
        tracing::info!(
            model = %path.display(),
            name = %info.name,
            workers = options.workers,
            intra_threads = threads,
            attention = info.supports_attention,
            "loaded ONNX policy"
        );
        Ok(Self { info, contract, path, pool })
    }

    /// The model's contract as read at load.
    pub fn contract(&self) -> &Contract {
        &self.contract
    }

    /// The model file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// What [`Backend::info`] answers, without the async call.
    pub fn backend_info(&self) -> &BackendInfo {
        &self.info
    }

    fn unsupported(&self) -> BackendError {
        BackendError::Unsupported(format!(
            "attention: ONNX model {} has no {ATTENTION_OUTPUT:?} output, so the attention probe \
             is unavailable (attention guidance fails open or closed per its fail mode); \
             export the readout token's attention per layer to enable it",
            self.path.display()
        ))
    }
}

fn backend_info(contract: &Contract, path: &Path) -> BackendInfo {
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("onnx-model");
    BackendInfo {
        name: contract.name.clone().unwrap_or_else(|| stem.to_string()),
        version: contract.version.clone().unwrap_or_else(|| "onnx".into()),
        num_layers: contract.num_layers,
        cameras: contract
            .cameras
            .iter()
            .map(|c| CameraSpec {
                name: c.name.clone(),
                width: c.width,
                height: c.height,
                tokens: TokenLayout {
                    grid_rows: c.grid_rows,
                    grid_cols: c.grid_cols,
                    token_offset: c.token_offset,
                },
                required: true,
            })
            .collect(),
        action_dim: contract.action_dim,
        action_horizon: contract.action_horizon,
        supports_attention: contract.attention.is_some(),
        supports_per_head: contract.attention.is_some(),
    }
}

#[async_trait::async_trait]
impl Backend for OnnxBackend {
    async fn info(&self) -> Result<BackendInfo, BackendError> {
        Ok(self.info.clone())
    }

    async fn predict(&self, request: PredictRequest<'_>) -> Result<ActionChunk, BackendError> {
        // Cheap checks here, so a bad observation never waits in the queue.
        self.contract.cameras_of(request.observation)?;
        match self.pool.submit(Task::Predict(request.observation.clone())).await? {
            Answer::Actions(a) => Ok(a),
            Answer::Attention(_) => Err(BackendError::Internal("onnx: mismatched answer".into())),
        }
    }

    async fn attention(
        &self,
        request: AttentionRequest<'_>,
    ) -> Result<Vec<CameraAttention>, BackendError> {
        if self.contract.attention.is_none() {
            return Err(self.unsupported());
        }
        if request.layer >= self.contract.num_layers {
            return Err(BackendError::InvalidInput {
                field: "layer".into(),
                reason: format!(
                    "layer {} out of range: the model has {} layers",
                    request.layer, self.contract.num_layers
                ),
            });
        }
        self.contract.cameras_of(request.observation)?;
        let task = ProbeTask {
            layer: request.layer,
            cameras: request.cameras.to_vec(),
            per_head: request.per_head,
        };
        match self.pool.submit(Task::Probe(request.observation.clone(), task)).await? {
            Answer::Attention(a) => Ok(a),
            Answer::Actions(_) => Err(BackendError::Internal("onnx: mismatched answer".into())),
        }
    }
}
