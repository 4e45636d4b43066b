//! The dedicated inference threads: a fixed set of std threads, each owning one session,
//! fed through one bounded queue; answers come back on oneshot channels.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use ata_backend_core::{ActionChunk, BackendError, CameraAttention, Observation};
use tokio::sync::oneshot;

use crate::runner::{ProbeTask, Runner};

pub(crate) enum Task {
    Predict(Observation),
    Probe(Observation, ProbeTask),
}

pub(crate) enum Answer {
    Actions(ActionChunk),
    Attention(Vec<CameraAttention>),
}

struct Job {
    task: Task,
    queued: Instant,
    reply: oneshot::Sender<Result<Answer, BackendError>>,
}

/// The worker threads. Dropping the pool closes the queue: each worker finishes the job it
/// is running and exits (its session is freed on its own thread).
pub(crate) struct Pool {
    queue: SyncSender<Job>,
    workers: usize,
    depth: usize,
    timeout: Duration,
}

impl Pool {
    pub fn start(runners: Vec<Runner>, depth: usize, timeout: Duration) -> Result<Self, String> {
        let (queue, rx) = sync_channel::<Job>(depth);
        let rx = Arc::new(Mutex::new(rx));
        let workers = runners.len();
        for (i, runner) in runners.into_iter().enumerate() {
            let rx = Arc::clone(&rx);
            std::thread::Builder::new()
                .name(format!("ata-onnx-{i}"))
                .spawn(move || work(runner, &rx))
                .map_err(|e| format!("starting inference thread {i}: {e}"))?;
        }
        Ok(Self { queue, workers, depth, timeout })
    }

    /// Queues `task` and waits for its answer without blocking the async runtime. Fails
    /// with `Overloaded` when `depth` calls are already waiting, and with `DeadlineExceeded`
    /// after `timeout` (a queued job is then skipped; a running one finishes unseen).
    pub async fn submit(&self, task: Task) -> Result<Answer, BackendError> {
        let (reply, answer) = oneshot::channel();
        let job = Job { task, queued: Instant::now(), reply };
        match self.queue.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                return Err(BackendError::Overloaded(format!(
                    "onnx: {} calls already queued for {} inference thread(s) (queue_depth {})",
                    self.depth, self.workers, self.depth
                )));
            }
            Err(TrySendError::Disconnected(_)) => {
                return Err(BackendError::Unavailable(
                    "onnx: the inference threads have stopped".into(),
                ));
            }
        }
        match tokio::time::timeout(self.timeout, answer).await {
            Ok(Ok(result)) => result,
            Ok(Err(_)) => {
                Err(BackendError::Internal("onnx: the inference thread dropped the call".into()))
            }
            Err(_) => Err(BackendError::DeadlineExceeded(format!(
                "onnx: no answer within {:?} (timeout)",
                self.timeout
            ))),
        }
    }
}

fn work(mut runner: Runner, rx: &Mutex<Receiver<Job>>) {
    loop {
        let job = {
            let guard = rx.lock().unwrap_or_else(PoisonError::into_inner);
            guard.recv()
        };
        let Ok(job) = job else { return };
        if job.reply.is_closed() {
            // The caller gave up (deadline, cancelled episode): skip the stale work.
            tracing::debug!(
                waited_ms = job.queued.elapsed().as_secs_f64() * 1e3,
                "onnx: dropped a cancelled call"
            );
            continue;
        }
        let result = catch_unwind(AssertUnwindSafe(|| match &job.task {
            Task::Predict(obs) => runner.predict(obs).map(Answer::Actions),
            Task::Probe(obs, probe) => runner.probe(obs, probe).map(Answer::Attention),
        }))
        .unwrap_or_else(|panic| {
            let msg = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            tracing::error!(%msg, "onnx: inference panicked");
            Err(BackendError::Internal(format!("onnx: inference panicked: {msg}")))
        });
        let _ = job.reply.send(result);
    }
}
