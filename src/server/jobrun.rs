//! The life of an accepted job on the replica that runs it: queue its work on the pool with a
//! progress reporter, watch for cancellation requested through other replicas while it runs,
//! then write its outcome to the state backend, retrying while the backend is unreachable so
//! a finished job is not lost to an outage. Both paths use it: a job run where it was
//! accepted (in-memory backend) and one taken from the shared queue ([`super::consumer`]).

use std::time::Duration;

use tokio::time::Instant;

use super::error::AppError;
use super::jobs::JobOutcome;
use super::state::AppState;
use super::state_clock::StateClock;
use super::work::{MatchResponse, MatchWork, run_match};
use crate::cancel::CancelFlag;

/// How often a running job asks a shared backend whether it was cancelled.
const CANCEL_POLL: Duration = Duration::from_millis(250);

/// The deadline of `work` started now: its `deadline_ms`, capped at the server's.
pub fn deadline(state: &AppState, work: &MatchWork) -> Instant {
    let max = state.config.deadline;
    let d = work
        .options
        .deadline_ms
        .map_or(max, |ms| Duration::from_millis(ms).min(max));
    Instant::now() + d
}

/// Queues job `id`'s `work` on the pool (a full queue is an `overloaded` error at once); its
/// stages are recorded in the backend as it reaches them. Returns the future of its result.
pub fn start(
    state: &AppState,
    id: &str,
    work: MatchWork,
    cancel: CancelFlag,
) -> Result<impl Future<Output = Result<MatchResponse, AppError>> + Send + 'static, AppError> {
    let until = deadline(state, &work);
    let (st, id) = (state.clone(), id.to_string());
    let rt = tokio::runtime::Handle::current();
    state.pool.start(cancel, until, move |c| {
        let report = |stage: &'static str, p: f64| {
            let (st, id) = (st.clone(), id.clone());
            // Fire and forget: the backend ignores a stage that arrives after the end.
            rt.spawn(async move {
                if let Err(e) = st.backend.set_job_stage(&id, stage, p).await {
                    tracing::debug!(job = %id, detail = %e.detail, "progress not recorded");
                }
            });
        };
        run_match(&st, &work, c, &report)
    })
}

/// Awaits `work`, then records its outcome for job `id`.
pub async fn complete(
    state: AppState,
    id: String,
    cancel: CancelFlag,
    work: impl Future<Output = Result<MatchResponse, AppError>>,
) {
    let outcome = watch(&state, &id, &cancel, work).await;
    record(&state, &id, outcome).await;
    state.running.remove(&id);
}

/// Awaits `work`; with a shared backend, sets `cancel` when a cancellation of `id` was
/// requested through another replica.
pub async fn watch(
    state: &AppState,
    id: &str,
    cancel: &CancelFlag,
    work: impl Future<Output = Result<MatchResponse, AppError>>,
) -> JobOutcome {
    let shared = state.backend.shared();
    let mut work = std::pin::pin!(work);
    let result = loop {
        tokio::select! {
            r = &mut work => break r,
            _ = tokio::time::sleep(CANCEL_POLL), if shared && !cancel.is_cancelled() => {
                // An unreachable backend is no cancellation; the next poll asks again. The
                // poll runs beside the work, so it is not charged to the job's state time.
                let asked = StateClock::default().scope(state.backend.cancel_requested(id));
                if let Ok(true) = asked.await {
                    cancel.cancel();
                }
            }
        }
    };
    JobOutcome::from_result(result, cancel.is_cancelled())
}

/// Writes the outcome, retrying with backoff (up to 5 s apart) for as long as the job's record
/// would live; a second completion of a final job is a no-op in every backend. `true` when
/// the backend took it (this call or an earlier completion wrote the final state).
pub async fn record(state: &AppState, id: &str, outcome: JobOutcome) -> bool {
    record_with(state, id, outcome, |o| state.backend.finish_job(id, o)).await
}

/// [`record`] through `write` (the shared queue's finish, which also acknowledges the entry).
pub async fn record_with<F, Fut>(state: &AppState, id: &str, outcome: JobOutcome, write: F) -> bool
where
    F: Fn(JobOutcome) -> Fut,
    Fut: Future<Output = Result<bool, AppError>>,
{
    let give_up = Instant::now()
        + state
            .config
            .redis
            .as_ref()
            .map_or(Duration::ZERO, |r| r.job_ttl);
    let mut wait = Duration::from_millis(100);
    loop {
        match write(outcome.clone()).await {
            Ok(_) => return true,
            Err(e) if Instant::now() < give_up => {
                tracing::warn!(job = %id, detail = %e.detail, "job outcome not recorded yet; retrying");
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(Duration::from_secs(5));
            }
            Err(e) => {
                tracing::error!(job = %id, detail = %e.detail, "job outcome lost: the state backend stayed unreachable");
                return false;
            }
        }
    }
}
