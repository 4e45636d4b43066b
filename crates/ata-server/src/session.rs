//! Episode sessions: per-episode step counter, resolved guidance and totals; a cap on open
//! episodes and idle-TTL eviction.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use ata_backend_core::clip;

use crate::error::ServeError;
use crate::report::{StepReport, Strategy, Timings};
use crate::settings::Guidance;

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Totals over an episode.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Summary {
    /// Successful steps.
    pub steps: u64,
    /// Steps with at least one strategy applied.
    pub guided_steps: u64,
    /// Steps with each strategy applied (strategies never applied are absent).
    pub applied_steps: BTreeMap<Strategy, u64>,
    /// Strategy outcomes that failed open.
    pub fail_open: u64,
    /// Failed calls.
    pub errors: u64,
    /// Sums of the per-call timings as reported (whole microseconds each).
    pub timings: Timings,
}

impl Summary {
    /// Adds one call's outcome.
    pub fn add(&mut self, outcome: Result<&StepReport, ()>) {
        match outcome {
            Ok(r) => {
                self.steps += 1;
                self.guided_steps += u64::from(r.any_applied());
                for s in Strategy::ALL {
                    if r.applied(s) {
                        *self.applied_steps.entry(s).or_default() += 1;
                    }
                }
                self.fail_open += r.fail_open_count();
                self.timings.add(&r.timings.whole_micros());
            }
            Err(()) => self.errors += 1,
        }
    }

    /// Steps with `strategy` applied.
    pub fn steps_with(&self, strategy: Strategy) -> u64 {
        self.applied_steps.get(&strategy).copied().unwrap_or(0)
    }
}

struct State {
    next_step: u64,
    last_used: Instant,
    summary: Summary,
}

/// One open episode.
pub struct Session {
    /// Opaque id.
    pub id: String,
    /// Guidance resolved at start.
    pub guidance: Arc<Guidance>,
    state: Mutex<State>,
}

impl Session {
    /// Claims the step index of a new call: the client's when given (counting continues from
    /// it), else the next one. The claim must be [finished](StepClaim::finish); a claim dropped
    /// unfinished (the controller cancelled or its deadline passed) counts as a failed call.
    pub fn begin_step(&self, client_step: Option<u64>) -> StepClaim<'_> {
        let mut s = lock(&self.state);
        let step = client_step.unwrap_or(s.next_step);
        s.next_step = step.saturating_add(1);
        s.last_used = Instant::now();
        StepClaim { session: self, step, finished: false }
    }

    /// Records the outcome of the call that claimed `step`. A failed call gives its index
    /// back (unless a later call already claimed the next one), so a controller that retries
    /// the same observation gets the same step.
    fn finish_step(&self, step: u64, outcome: Result<&StepReport, ()>) {
        let mut s = lock(&self.state);
        if outcome.is_err() && s.next_step == step.saturating_add(1) {
            s.next_step = step;
        }
        s.summary.add(outcome);
        s.last_used = Instant::now();
    }

    /// The totals so far.
    pub fn summary(&self) -> Summary {
        lock(&self.state).summary.clone()
    }

    fn idle_since(&self) -> Instant {
        lock(&self.state).last_used
    }
}

/// A step index claimed by one call of an episode.
pub struct StepClaim<'a> {
    session: &'a Session,
    step: u64,
    finished: bool,
}

impl StepClaim<'_> {
    /// The claimed step index.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// Records how the call ended.
    pub fn finish(mut self, outcome: Result<&StepReport, ()>) {
        self.finished = true;
        self.session.finish_step(self.step, outcome);
    }
}

impl Drop for StepClaim<'_> {
    fn drop(&mut self) {
        if !self.finished {
            self.session.finish_step(self.step, Err(()));
        }
    }
}

/// All open episodes.
pub struct SessionStore {
    map: Mutex<HashMap<String, Arc<Session>>>,
    cap: usize,
    ttl: Duration,
}

impl SessionStore {
    /// A store holding at most `cap` episodes, each closed after `ttl` without calls.
    pub fn new(cap: usize, ttl: Duration) -> Self {
        Self { map: Mutex::new(HashMap::new()), cap, ttl }
    }

    /// Opens an episode; RESOURCE_EXHAUSTED when `cap` are open (after evicting idle ones).
    pub fn start(&self, guidance: Arc<Guidance>) -> Result<Arc<Session>, ServeError> {
        let now = Instant::now();
        let mut map = lock(&self.map);
        if map.len() >= self.cap {
            let ttl = self.ttl;
            map.retain(|_, s| now.saturating_duration_since(s.idle_since()) <= ttl);
        }
        if map.len() >= self.cap {
            return Err(ServeError::ResourceExhausted(format!(
                "max_episodes: {} episodes are open, the limit is {}; end one with EndEpisode or wait for the idle TTL ({} s)",
                map.len(),
                self.cap,
                self.ttl.as_secs()
            )));
        }
        let id = uuid::Uuid::new_v4().simple().to_string();
        let session = Arc::new(Session {
            id: id.clone(),
            guidance,
            state: Mutex::new(State { next_step: 0, last_used: now, summary: Summary::default() }),
        });
        map.insert(id, Arc::clone(&session));
        Ok(session)
    }

    /// The open episode `id`; NOT_FOUND when unknown or idle past the TTL.
    pub fn get(&self, id: &str) -> Result<Arc<Session>, ServeError> {
        let mut map = lock(&self.map);
        let Some(s) = map.get(id) else {
            return Err(ServeError::NotFound(format!(
                "unknown episode {} (never started, ended, or closed after {} s idle)",
                clip(id),
                self.ttl.as_secs()
            )));
        };
        if Instant::now().saturating_duration_since(s.idle_since()) > self.ttl {
            map.remove(id);
            return Err(ServeError::NotFound(format!(
                "episode {} was closed after {} s idle",
                clip(id),
                self.ttl.as_secs()
            )));
        }
        Ok(Arc::clone(s))
    }

    /// Closes episode `id` and returns it.
    pub fn end(&self, id: &str) -> Result<Arc<Session>, ServeError> {
        lock(&self.map)
            .remove(id)
            .ok_or_else(|| ServeError::NotFound(format!("unknown episode {}", clip(id))))
    }

    /// Closes every episode idle longer than the TTL at `now`; returns how many.
    pub fn evict_idle(&self, now: Instant) -> usize {
        let mut map = lock(&self.map);
        let before = map.len();
        let ttl = self.ttl;
        map.retain(|_, s| now.saturating_duration_since(s.idle_since()) <= ttl);
        before - map.len()
    }

    /// Open episodes.
    pub fn len(&self) -> usize {
        lock(&self.map).len()
    }

    /// Whether no episode is open.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The idle TTL.
    pub fn ttl(&self) -> Duration {
        self.ttl
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::settings::Fixed;
    use ata_backend_core::Backend;

    fn guidance() -> Arc<Guidance> {
        let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
        let info = rt.block_on(ata_backend_mock::MockBackend::default().info()).unwrap();
        let fixed = Fixed {
            tool_axis: [0.0, 0.0, 1.0],
            background: [128; 3],
            per_head: false,
            attention_map: ata_guidance::AttentionMap::Raw,
        };
        Arc::new(Guidance::baseline(&fixed, &info).unwrap())
    }

    #[test]
    fn summary_sums_the_reported_microseconds_and_counts_strategies() {
        use crate::report::{Strategy, StrategyReport};
        let step = |micros_and_nanos: u64, applied: &[Strategy]| StepReport {
            step: 0,
            plan: ata_guidance::StepPlan::default(),
            layer: 0,
            strategies: applied.iter().map(|&s| StrategyReport::applied(s, "front")).collect(),
            timings: Timings {
                total: Duration::from_nanos(micros_and_nanos),
                ..Timings::default()
            },
        };
        let mut summary = Summary::default();
        // Each call reports 10 µs (10.9 truncated); the sum is 30 µs, not 32.7.
        for applied in [&[Strategy::Attention][..], &[Strategy::Attention, Strategy::Action], &[]] {
            summary.add(Ok(&step(10_900, applied)));
        }
        assert_eq!(summary.timings.total, Duration::from_micros(30));
        assert_eq!((summary.steps, summary.guided_steps), (3, 2));
        assert_eq!(
            summary.applied_steps.into_iter().collect::<Vec<_>>(),
            vec![(Strategy::Attention, 2), (Strategy::Action, 1)]
        );
    }

    #[test]
    fn cap_not_found_and_steps() {
        let store = SessionStore::new(2, Duration::from_secs(60));
        let a = store.start(guidance()).unwrap();
        let _b = store.start(guidance()).unwrap();
        let e = store.start(guidance()).err().unwrap();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.to_string().contains("limit is 2"));
        let report = StepReport {
            step: 0,
            plan: ata_guidance::StepPlan::default(),
            layer: 0,
            strategies: Vec::new(),
            timings: Timings::default(),
        };
        let ok = |step: Option<u64>| {
            let claim = a.begin_step(step);
            let n = claim.step();
            claim.finish(Ok(&report));
            n
        };
        assert_eq!((ok(None), ok(None), ok(Some(10)), ok(None)), (0, 1, 10, 11));
        let failed = a.begin_step(None);
        assert_eq!(failed.step(), 12);
        failed.finish(Err(()));
        let abandoned = a.begin_step(None);
        assert_eq!(abandoned.step(), 12, "a failed step is claimed again");
        drop(abandoned);
        assert_eq!(ok(None), 12, "an abandoned call does not consume its step");
        assert_eq!(a.summary().steps, 5);
        assert_eq!(a.summary().errors, 2);
        assert_eq!(store.get("nope").err().unwrap().code(), tonic::Code::NotFound);
        store.end(&a.id).unwrap();
        assert_eq!(store.get(&a.id).err().unwrap().code(), tonic::Code::NotFound);
        assert!(store.start(guidance()).is_ok());
    }

    #[test]
    fn idle_episodes_are_evicted() {
        let store = SessionStore::new(1, Duration::from_secs(5));
        let a = store.start(guidance()).unwrap();
        assert_eq!(store.evict_idle(Instant::now()), 0);
        assert_eq!(store.evict_idle(Instant::now() + Duration::from_secs(6)), 1);
        assert!(store.get(&a.id).is_err());
        assert!(store.is_empty());
    }
}
