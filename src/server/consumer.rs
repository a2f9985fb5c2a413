//! This replica's consumer of the shared work queue ([`RedisQueue`]): takes jobs while it has
//! free workers, runs each through [`super::jobrun`] with its claim renewed, records the
//! outcome and acknowledges the entry. Started when the replica becomes ready; stopped by
//! [`AppState::stop_consuming`] (at shutdown: what is still queued stays for the others).
//!
//! A job is acknowledged only once its outcome is in Redis, so a replica that dies leaves its
//! jobs pending; another replica takes them after the visibility timeout. A draining replica
//! hands back at once ([`RedisQueue::release`]) what it took but will not finish: entries a
//! read returned after the drain began, jobs not yet started, jobs cancelled at the drain's
//! end. An outage of Redis pauses the loop, which resumes by itself.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::backend::redis_queue::{Entry, RedisQueue, Start};
use super::error::AppError;
use super::jobs::JobOutcome;
use super::state::AppState;
use super::state_clock::StateClock;
use crate::cancel::CancelFlag;

/// Takes and runs jobs until stopped: at most one per worker of the pool at a time, and none
/// while synchronous requests wait for a worker.
pub async fn run(state: AppState, queue: Arc<RedisQueue>) {
    let permits = Arc::new(Semaphore::new(state.pool.workers()));
    let visibility = queue.settings().visibility_timeout;
    let reclaim_every = (visibility / 4).clamp(Duration::from_millis(250), Duration::from_secs(5));
    let mut last_reclaim: Option<tokio::time::Instant> = None;
    let mut group_ready = false;
    let mut backoff = Duration::from_millis(100);
    tracing::info!("taking jobs from the shared queue");
    while !state.stop.is_stopped() {
        if !group_ready {
            if let Err(e) = queue.ensure_group().await {
                tracing::warn!(detail = %e.detail, "job queue unavailable; retrying");
                pause(&state, &mut backoff).await;
                continue;
            }
            group_ready = true;
        }
        let first = tokio::select! {
            p = permits.clone().acquire_owned() => p,
            _ = state.stop.stopped() => break,
        };
        let Ok(first) = first else { break };
        let mut held = vec![first];
        while let Ok(p) = permits.clone().try_acquire_owned() {
            held.push(p);
        }
        if state.pool.queued() > 0 {
            drop(held);
            tokio::time::sleep(Duration::from_millis(20)).await;
            continue;
        }
        let due = last_reclaim.is_none_or(|t| t.elapsed() >= reclaim_every);
        let got = if due {
            last_reclaim = Some(tokio::time::Instant::now());
            match queue.reclaim(held.len()).await {
                Ok(v) if v.is_empty() => queue.read_new(held.len()).await,
                other => other,
            }
        } else {
            queue.read_new(held.len()).await
        };
        match got {
            Ok(entries) if state.stop.is_stopped() => {
                // Taken by a read that was waiting when the drain began: hand them back at
                // once instead of starting work on a replica that is going away.
                for entry in &entries {
                    hand_back(&queue, entry, false).await;
                }
                break;
            }
            Ok(entries) => {
                backoff = Duration::from_millis(100);
                for entry in entries {
                    // Never more entries than permits (the reads ask for `held.len()`); an
                    // extra one would stay pending and be reclaimed.
                    let Some(permit) = held.pop() else { break };
                    // Counted as this replica's from now on, so a drain waits for it.
                    let taken = Taken::new(&state, &entry.job);
                    let job = entry.job.clone();
                    let run = run_entry(state.clone(), queue.clone(), entry, permit, taken);
                    tokio::spawn(async move {
                        let clock = StateClock::default();
                        clock.clone().scope(run).await;
                        clock.record("job run");
                        let state_ms = clock.elapsed().as_secs_f64() * 1e3;
                        tracing::info!(%job, state_ms, "job run ended");
                    });
                }
            }
            Err(e) => {
                tracing::warn!(detail = %e.detail, "job queue read failed; retrying");
                group_ready = false;
                drop(held);
                pause(&state, &mut backoff).await;
            }
        }
    }
    state.consumer_stopped();
    tracing::info!("stopped taking jobs from the shared queue");
}

/// A taken entry's place in [`AppState::running`], from the read until its outcome is
/// recorded or it is handed back (whichever way `run_entry` ends).
struct Taken {
    state: AppState,
    id: String,
    cancel: CancelFlag,
}

impl Taken {
    fn new(state: &AppState, id: &str) -> Self {
        let cancel = CancelFlag::new();
        state.running.insert(id, cancel.clone());
        Self {
            state: state.clone(),
            id: id.to_string(),
            cancel,
        }
    }
}

impl Drop for Taken {
    fn drop(&mut self) {
        self.state.running.remove(&self.id);
    }
}

/// Gives an entry back to the queue for another replica (logged when Redis cannot take it:
/// then it stays pending and is reclaimed after the visibility timeout).
async fn hand_back(queue: &RedisQueue, entry: &Entry, started: bool) {
    match queue.release(entry, started).await {
        Ok(true) => tracing::info!(job = %entry.job, "job handed back to the shared queue"),
        Ok(false) => {}
        Err(e) => {
            tracing::warn!(job = %entry.job, detail = %e.detail, "job not handed back; left for a reclaim")
        }
    }
}

async fn pause(state: &AppState, backoff: &mut Duration) {
    tokio::select! {
        _ = tokio::time::sleep(*backoff) => {}
        _ = state.stop.stopped() => {}
    }
    *backoff = (*backoff * 2).min(Duration::from_secs(5));
}

/// Runs one taken entry to its outcome; leaves it pending (for a reclaim) whenever Redis
/// cannot confirm what happened.
async fn run_entry(
    state: AppState,
    queue: Arc<RedisQueue>,
    entry: Entry,
    _permit: OwnedSemaphorePermit,
    taken: Taken,
) {
    let id = entry.job.clone();
    let max = queue.settings().max_attempts;
    let request = match queue.start(&id).await {
        Err(e) => {
            tracing::warn!(job = %id, detail = %e.detail, "job not started; left for a reclaim");
            return;
        }
        Ok((Start::Gone | Start::Final, _)) => {
            let _ = queue.ack(&entry).await;
            return;
        }
        Ok((Start::Attempt(n), _)) if n > max => {
            metrics::counter!("pdcmatch_jobs_poisoned_total").increment(1);
            let e = AppError::internal(format!(
                "job {id} was started {} times without finishing (each replica running it \
                 died or stopped); it is failed instead of retried (--job-max-attempts {max}); \
                 check its input and submit it again",
                n - 1
            ));
            finish_and_ack(&state, &queue, &entry, JobOutcome::Failed(e.problem())).await;
            return;
        }
        Ok((Start::Attempt(_), request)) => request,
    };
    let work = match request {
        Some(fields) => super::jobspec::decode(&state, &id, &fields).await,
        None => Err(AppError::internal(format!(
            "the stored request of job {id} expired or was lost; submit the job again"
        ))),
    };
    let work = match work {
        Ok(w) => w,
        Err(e) if e.code == "backend_unavailable" => return,
        Err(e) => {
            finish_and_ack(&state, &queue, &entry, JobOutcome::Failed(e.problem())).await;
            return;
        }
    };
    let cancel = taken.cancel.clone();
    let handle = loop {
        if state.stop.is_stopped() {
            // The drain began before any work: another replica runs it now.
            hand_back(&queue, &entry, true).await;
            return;
        }
        match super::jobrun::start(&state, &id, work.clone(), cancel.clone()) {
            Ok(h) => break h,
            // The pool's queue is full of synchronous requests: wait for room.
            Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
        }
    };
    let heartbeat = tokio::spawn(renew(
        queue.clone(),
        entry.entry.clone(),
        queue.settings().visibility_timeout / 3,
    ));
    let outcome = super::jobrun::watch(&state, &id, &cancel, handle).await;
    heartbeat.abort();
    if matches!(outcome, JobOutcome::Cancelled)
        && !state.backend.cancel_requested(&id).await.unwrap_or(false)
    {
        // Cancelled by this replica's shutdown, not by a client: another replica runs it.
        tracing::info!(job = %id, "job interrupted by shutdown; handing it to another replica");
        hand_back(&queue, &entry, false).await;
        return;
    }
    finish_and_ack(&state, &queue, &entry, outcome).await;
}

/// Writes the outcome and acknowledges the entry in one script, retried while Redis is away;
/// an entry left pending meanwhile is reclaimed, found final and acknowledged then.
async fn finish_and_ack(state: &AppState, queue: &RedisQueue, entry: &Entry, outcome: JobOutcome) {
    let write = |o: JobOutcome| async move { queue.finish(entry, &o).await };
    super::jobrun::record_with(state, &entry.job, outcome, write).await;
}

/// Renews the claim of `entry` every `every` until aborted.
async fn renew(queue: Arc<RedisQueue>, entry: String, every: Duration) {
    let every = every.max(Duration::from_millis(100));
    loop {
        tokio::time::sleep(every).await;
        if let Err(e) = queue.touch(&entry).await {
            tracing::warn!(entry = %entry, detail = %e.detail, "job claim not renewed");
        }
    }
}
