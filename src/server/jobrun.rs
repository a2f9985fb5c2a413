//! The life of an accepted job on the replica that runs it: watch for cancellation requested
//! through other replicas while it runs, then write its outcome to the state backend,
//! retrying while the backend is unreachable so a finished job is not lost to an outage.

use std::time::Duration;

use super::error::AppError;
use super::jobs::JobOutcome;
use super::state::AppState;
use super::work::MatchResponse;
use crate::cancel::CancelFlag;

/// How often a running job asks a shared backend whether it was cancelled.
const CANCEL_POLL: Duration = Duration::from_millis(250);

/// Awaits `work`, then records its outcome for job `id`.
pub async fn complete(
    state: AppState,
    id: String,
    cancel: CancelFlag,
    work: impl Future<Output = Result<MatchResponse, AppError>>,
) {
    let shared = state.backend.shared();
    let mut work = std::pin::pin!(work);
    let result = loop {
        tokio::select! {
            r = &mut work => break r,
            _ = tokio::time::sleep(CANCEL_POLL), if shared && !cancel.is_cancelled() => {
                // An unreachable backend is no cancellation; the next poll asks again.
                if let Ok(true) = state.backend.cancel_requested(&id).await {
                    cancel.cancel();
                }
            }
        }
    };
    let outcome = JobOutcome::from_result(result, cancel.is_cancelled());
    record(&state, &id, outcome).await;
    state.running.remove(&id);
}

/// Writes the outcome, retrying with backoff (up to 5 s apart) for as long as the job's record
/// would live; a second completion of a final job is a no-op in every backend.
async fn record(state: &AppState, id: &str, outcome: JobOutcome) {
    let give_up = tokio::time::Instant::now()
        + state
            .config
            .redis
            .as_ref()
            .map_or(Duration::ZERO, |r| r.job_ttl);
    let mut wait = Duration::from_millis(100);
    loop {
        match state.backend.finish_job(id, outcome.clone()).await {
            Ok(_) => return,
            Err(e) if tokio::time::Instant::now() < give_up => {
                tracing::warn!(job = %id, detail = %e.detail, "job outcome not recorded yet; retrying");
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(Duration::from_secs(5));
            }
            Err(e) => {
                tracing::error!(job = %id, detail = %e.detail, "job outcome lost: the state backend stayed unreachable");
                return;
            }
        }
    }
}
