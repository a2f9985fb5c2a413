//! The state time of one request or one job run: the summed round trips to the shared state
//! backend (Redis) that it waited for.
//!
//! Per-operation histograms (`pdcmatch_backend_request_duration_seconds`) say how long each kind
//! of call takes, but not what one request pays in all: that is a sum over its calls, and its
//! p99 is not the sum of the calls' p99s. A [`StateClock`] is that sum for one unit of work. It
//! is scoped to the task that serves a request (or runs a queued job) and to the pool worker
//! that runs the request's pipeline (shared-cache lookups happen there), so every backend call
//! made on the request's behalf is charged to it. Calls the request does not wait for (job
//! progress written by fire-and-forget tasks, a job's heartbeat) run in tasks of their own and
//! are not charged.
//!
//! The sums go to `pdcmatch_backend_state_seconds{path}`, one observation per request or job
//! run that made at least one backend call (so the embedded memory backend records none).

use std::cell::RefCell;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Nanoseconds of backend round trips and their count, shared by the clones of one clock.
#[derive(Clone, Debug, Default)]
pub struct StateClock(Arc<(AtomicU64, AtomicU64)>);

tokio::task_local! {
    static TASK_CLOCK: StateClock;
}

thread_local! {
    static THREAD_CLOCK: RefCell<Option<StateClock>> = const { RefCell::new(None) };
}

/// The histogram of per-request (per job run) state time.
pub const METRIC: &str = "pdcmatch_backend_state_seconds";

impl StateClock {
    /// The clock of the running task, else the one the current thread [`entered`](Self::enter).
    pub fn current() -> Option<StateClock> {
        TASK_CLOCK
            .try_with(Clone::clone)
            .ok()
            .or_else(|| THREAD_CLOCK.with(|c| c.borrow().clone()))
    }

    /// Adds one backend call of duration `d` to the current clock, if there is one.
    pub fn charge(d: Duration) {
        if let Some(c) = Self::current() {
            let nanos = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
            c.0.0.fetch_add(nanos, Ordering::Relaxed);
            c.0.1.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// The summed duration of the calls charged so far.
    pub fn elapsed(&self) -> Duration {
        Duration::from_nanos(self.0.0.load(Ordering::Relaxed))
    }

    /// How many calls were charged.
    pub fn calls(&self) -> u64 {
        self.0.1.load(Ordering::Relaxed)
    }

    /// Runs `fut` with this clock as its task's clock.
    pub async fn scope<F: Future>(self, fut: F) -> F::Output {
        TASK_CLOCK.scope(self, fut).await
    }

    /// Runs `f` on this thread with this clock as the thread's clock (for blocking work done
    /// on a request's behalf outside its task: the worker pool), restoring the previous one.
    pub fn enter<R>(self, f: impl FnOnce() -> R) -> R {
        struct Restore(Option<StateClock>);
        impl Drop for Restore {
            fn drop(&mut self) {
                let prev = self.0.take();
                THREAD_CLOCK.with(|c| *c.borrow_mut() = prev);
            }
        }
        let _restore = Restore(THREAD_CLOCK.with(|c| c.borrow_mut().replace(self)));
        f()
    }

    /// Records the sum under `path` (a route, or `job run`) when any call was charged.
    pub fn record(&self, path: &str) {
        if self.calls() > 0 {
            metrics::histogram!(METRIC, "path" => path.to_string())
                .record(self.elapsed().as_secs_f64());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn charges_reach_the_scoped_task_and_the_entered_thread_only() {
        StateClock::charge(Duration::from_millis(5)); // no clock: ignored
        let clock = StateClock::default();
        let inner = clock.clone();
        clock
            .clone()
            .scope(async move {
                StateClock::charge(Duration::from_millis(2));
                // A worker thread running this request's pipeline charges the same clock.
                let c = StateClock::current();
                std::thread::spawn(move || {
                    StateClock::charge(Duration::from_millis(100)); // not entered: ignored
                    if let Some(c) = c {
                        c.enter(|| StateClock::charge(Duration::from_millis(3)));
                    }
                    StateClock::charge(Duration::from_millis(100)); // restored: ignored
                })
                .join()
                .unwrap();
                // A spawned task (fire and forget) is not charged.
                tokio::spawn(async { StateClock::charge(Duration::from_millis(50)) })
                    .await
                    .unwrap();
                assert_eq!(inner.calls(), 2);
            })
            .await;
        assert_eq!(clock.calls(), 2);
        assert_eq!(clock.elapsed(), Duration::from_millis(5));
        StateClock::charge(Duration::from_millis(7)); // out of scope again
        assert_eq!(clock.calls(), 2);
    }
}
