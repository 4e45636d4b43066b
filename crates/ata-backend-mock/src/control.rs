use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};
use std::time::Duration;

use ata_backend_core::{BackendError, CallContext, Observation};
use tokio::sync::watch;

/// Most predict calls kept by the recorder.
const MAX_RECORDED: usize = 10_000;

/// One recorded predict call.
#[derive(Debug, Clone, PartialEq)]
pub struct Received {
    /// The call's context.
    pub context: CallContext,
    /// The observation exactly as the policy received it.
    pub observation: Observation,
}

/// Test controls shared between a [`crate::MockBackend`] and a test: outage, failure
/// injection, extra latency, a gate that holds predict calls in flight, and a recorder.
pub struct MockControl {
    down: AtomicBool,
    fail_predict: Mutex<(u32, Option<BackendError>)>,
    fail_attention: Mutex<(u32, Option<BackendError>)>,
    extra_attention_us: AtomicU64,
    gate: watch::Sender<bool>,
    in_flight: watch::Sender<u64>,
    recording: AtomicBool,
    received: Mutex<Vec<Received>>,
    predict_calls: AtomicU64,
    attention_calls: AtomicU64,
}

impl Default for MockControl {
    fn default() -> Self {
        Self {
            down: AtomicBool::new(false),
            fail_predict: Mutex::new((0, None)),
            fail_attention: Mutex::new((0, None)),
            extra_attention_us: AtomicU64::new(0),
            gate: watch::Sender::new(true),
            in_flight: watch::Sender::new(0),
            recording: AtomicBool::new(false),
            received: Mutex::new(Vec::new()),
            predict_calls: AtomicU64::new(0),
            attention_calls: AtomicU64::new(0),
        }
    }
}

/// Decrements the in-flight count when a predict call ends.
pub(crate) struct InFlight<'a>(&'a watch::Sender<u64>);

impl Drop for InFlight<'_> {
    fn drop(&mut self) {
        self.0.send_modify(|n| *n = n.saturating_sub(1));
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn take_failure(slot: &Mutex<(u32, Option<BackendError>)>) -> Option<BackendError> {
    let mut slot = lock(slot);
    if slot.0 == 0 {
        return None;
    }
    slot.0 -= 1;
    slot.1.clone()
}

impl MockControl {
    /// While `down`, every call answers [`BackendError::Unavailable`].
    pub fn set_down(&self, down: bool) {
        self.down.store(down, Ordering::SeqCst);
    }

    /// The next `n` predict calls fail with `error`.
    pub fn fail_next_predict(&self, n: u32, error: BackendError) {
        *lock(&self.fail_predict) = (n, Some(error));
    }

    /// The next `n` attention calls fail with `error`.
    pub fn fail_next_attention(&self, n: u32, error: BackendError) {
        *lock(&self.fail_attention) = (n, Some(error));
    }

    /// Adds `extra` to every attention call (e.g. to run past the probe budget).
    pub fn set_attention_delay(&self, extra: Duration) {
        self.extra_attention_us.store(extra.as_micros() as u64, Ordering::SeqCst);
    }

    /// Closes the gate: predict calls wait (in flight) until [`MockControl::release`].
    pub fn hold(&self) {
        self.gate.send_replace(false);
    }

    /// Opens the gate.
    pub fn release(&self) {
        self.gate.send_replace(true);
    }

    /// Waits until at least `n` predict calls are in flight (held or running).
    pub async fn wait_in_flight(&self, n: u64) {
        let mut rx = self.in_flight.subscribe();
        // The sender lives in `self`, so the channel cannot close while we wait.
        let _ = rx.wait_for(|v| *v >= n).await;
    }

    /// Predict calls currently in flight.
    pub fn in_flight(&self) -> u64 {
        *self.in_flight.borrow()
    }

    /// Records every predict call's observation (off by default, capped at 10,000).
    pub fn set_recording(&self, on: bool) {
        self.recording.store(on, Ordering::SeqCst);
    }

    /// The recorded predict calls, oldest first.
    pub fn received(&self) -> Vec<Received> {
        lock(&self.received).clone()
    }

    /// Forgets the recorded calls.
    pub fn clear_received(&self) {
        lock(&self.received).clear();
    }

    /// Predict calls so far (including failed ones).
    pub fn predict_calls(&self) -> u64 {
        self.predict_calls.load(Ordering::SeqCst)
    }

    /// Attention calls so far (including failed ones).
    pub fn attention_calls(&self) -> u64 {
        self.attention_calls.load(Ordering::SeqCst)
    }

    pub(crate) fn check_down(&self) -> Result<(), BackendError> {
        if self.down.load(Ordering::SeqCst) {
            return Err(BackendError::Unavailable("mock backend is down".into()));
        }
        Ok(())
    }

    pub(crate) async fn enter_predict(&self) -> Result<InFlight<'_>, BackendError> {
        self.predict_calls.fetch_add(1, Ordering::SeqCst);
        self.check_down()?;
        if let Some(e) = take_failure(&self.fail_predict) {
            return Err(e);
        }
        self.in_flight.send_modify(|n| *n += 1);
        let guard = InFlight(&self.in_flight);
        let mut gate = self.gate.subscribe();
        let _ = gate.wait_for(|open| *open).await;
        Ok(guard)
    }

    pub(crate) fn enter_attention(&self) -> Result<(), BackendError> {
        self.attention_calls.fetch_add(1, Ordering::SeqCst);
        self.check_down()?;
        match take_failure(&self.fail_attention) {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    pub(crate) fn extra_attention_latency(&self) -> Duration {
        Duration::from_micros(self.extra_attention_us.load(Ordering::SeqCst))
    }

    pub(crate) fn record(&self, context: &CallContext, observation: &Observation) {
        if self.recording.load(Ordering::SeqCst) {
            let mut r = lock(&self.received);
            if r.len() < MAX_RECORDED {
                r.push(Received { context: context.clone(), observation: observation.clone() });
            }
        }
    }
}
