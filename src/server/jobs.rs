//! Asynchronous match jobs (`/v1/jobs`): state, progress, timestamps, results, cancellation and
//! `Idempotency-Key` handling. Finished jobs are kept for polling up to a bound, oldest
//! forgotten first.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use axum::http::StatusCode;
use serde::Serialize;

use super::error::{AppError, Problem};
use super::time::{Timestamp, now};
use crate::cancel::CancelFlag;
use crate::response::MatchResponse;

/// The lifecycle of a job.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    pub const ALL: [JobState; 5] = [
        Self::Queued,
        Self::Running,
        Self::Succeeded,
        Self::Failed,
        Self::Cancelled,
    ];

    pub fn label(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Running => "running",
            Self::Succeeded => "succeeded",
            Self::Failed => "failed",
            Self::Cancelled => "cancelled",
        }
    }

    pub fn is_final(self) -> bool {
        matches!(self, Self::Succeeded | Self::Failed | Self::Cancelled)
    }
}

/// One job, shared by the store and the worker running it.
pub struct Job {
    pub id: String,
    pub cancel: CancelFlag,
    fingerprint: [u8; 32],
    created: Timestamp,
    inner: Mutex<JobInner>,
}

struct JobInner {
    state: JobState,
    stage: Option<&'static str>,
    progress: f64,
    started: Option<Timestamp>,
    finished: Option<Timestamp>,
    result: Option<Arc<MatchResponse>>,
    error: Option<Problem>,
}

/// The JSON view of a job.
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
#[schema(as = Job)]
pub struct JobView {
    pub id: String,
    pub status: JobState,
    /// Coarse fraction done, from the stage reached (prepare source, prepare target, match).
    #[schema(minimum = 0.0, maximum = 1.0)]
    pub progress: f64,
    /// `prepare_source`, `prepare_target` or `match`, while running.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<String>)]
    pub stage: Option<&'static str>,
    #[schema(format = DateTime)]
    pub created_at: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(format = DateTime)]
    pub started_at: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(format = DateTime)]
    pub finished_at: Option<String>,
    /// The match, once `succeeded`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub result: Option<Arc<MatchResponse>>,
    /// Why it failed, once `failed`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<Problem>,
}

impl Job {
    fn lock(&self) -> std::sync::MutexGuard<'_, JobInner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn state(&self) -> JobState {
        self.lock().state
    }

    /// Called by the worker at each stage; the first call marks the job running.
    pub fn set_stage(&self, stage: &'static str, progress: f64) {
        let mut s = self.lock();
        if s.state == JobState::Queued {
            s.state = JobState::Running;
            s.started = Some(now());
        }
        if s.state == JobState::Running {
            s.stage = Some(stage);
            s.progress = progress;
        }
    }

    /// Records the outcome; a job cancelled on request stays cancelled whatever it returned.
    pub fn finish(&self, outcome: Result<MatchResponse, AppError>) {
        let mut s = self.lock();
        if s.state.is_final() {
            return;
        }
        s.finished = Some(now());
        match outcome {
            Ok(r) => {
                s.state = JobState::Succeeded;
                s.progress = 1.0;
                s.result = Some(Arc::new(r));
            }
            Err(e) if self.cancel.is_cancelled() && e.code == "cancelled" => {
                s.state = JobState::Cancelled;
            }
            Err(e) => {
                s.state = JobState::Failed;
                s.error = Some(e.problem());
            }
        }
        s.stage = None;
    }

    /// Cancels the job: a queued job is cancelled at once, a running one at its next check.
    pub fn cancel(&self) {
        self.cancel.cancel();
        let mut s = self.lock();
        if s.state == JobState::Queued {
            s.state = JobState::Cancelled;
            s.finished = Some(now());
        }
    }

    pub fn view(&self) -> JobView {
        let s = self.lock();
        JobView {
            id: self.id.clone(),
            status: s.state,
            progress: s.progress,
            stage: s.stage,
            created_at: self.created.rfc3339(),
            started_at: s.started.map(Timestamp::rfc3339),
            finished_at: s.finished.map(Timestamp::rfc3339),
            result: s.result.clone(),
            error: s.error.clone(),
        }
    }
}

/// All jobs plus the idempotency-key index.
pub struct JobStore {
    inner: Mutex<Jobs>,
    max_finished: usize,
}

#[derive(Default)]
struct Jobs {
    by_id: HashMap<String, Arc<Job>>,
    by_key: HashMap<String, String>,
    order: VecDeque<String>,
}

impl JobStore {
    pub fn new(max_finished: usize) -> Self {
        Self {
            inner: Mutex::new(Jobs::default()),
            max_finished: max_finished.max(1),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Jobs> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn get(&self, id: &str) -> Option<Arc<Job>> {
        self.lock().by_id.get(id).cloned()
    }

    /// Creates a job, or returns the existing job of `idempotency_key` (`false` = not new).
    /// The same key with a different request body is a 422 problem.
    pub fn create(
        &self,
        fingerprint: [u8; 32],
        idempotency_key: Option<&str>,
    ) -> Result<(Arc<Job>, bool), AppError> {
        let mut jobs = self.lock();
        if let Some(key) = idempotency_key
            && let Some(existing) = jobs.by_key.get(key).and_then(|id| jobs.by_id.get(id))
        {
            if existing.fingerprint != fingerprint {
                return Err(AppError::new(
                    StatusCode::UNPROCESSABLE_ENTITY,
                    "idempotency_key_reused",
                    "this Idempotency-Key was used with a different request body",
                ));
            }
            return Ok((existing.clone(), false));
        }
        let job = Arc::new(Job {
            id: uuid::Uuid::new_v4().simple().to_string(),
            cancel: CancelFlag::new(),
            fingerprint,
            created: now(),
            inner: Mutex::new(JobInner {
                state: JobState::Queued,
                stage: None,
                progress: 0.0,
                started: None,
                finished: None,
                result: None,
                error: None,
            }),
        });
        jobs.by_id.insert(job.id.clone(), job.clone());
        if let Some(key) = idempotency_key {
            jobs.by_key.insert(key.to_string(), job.id.clone());
        }
        jobs.order.push_back(job.id.clone());
        self.evict(&mut jobs);
        Ok((job, true))
    }

    /// Forgets a job that never started (its submission was refused).
    pub fn discard(&self, id: &str) {
        let mut jobs = self.lock();
        jobs.by_id.remove(id);
        jobs.by_key.retain(|_, v| v != id);
        jobs.order.retain(|v| v != id);
    }

    /// Drops the oldest finished jobs beyond the bound (unfinished ones are never dropped).
    fn evict(&self, jobs: &mut Jobs) {
        let finished = jobs.by_id.values().filter(|j| j.state().is_final()).count();
        let mut excess = finished.saturating_sub(self.max_finished);
        let mut i = 0;
        while excess > 0 && i < jobs.order.len() {
            let id = jobs.order[i].clone();
            if jobs.by_id.get(&id).is_some_and(|j| j.state().is_final()) {
                jobs.by_id.remove(&id);
                jobs.by_key.retain(|_, v| *v != id);
                jobs.order.remove(i);
                excess -= 1;
            } else {
                i += 1;
            }
        }
    }

    /// Jobs per state (for metrics).
    pub fn counts(&self) -> HashMap<JobState, usize> {
        let jobs = self.lock();
        let mut out = HashMap::new();
        for j in jobs.by_id.values() {
            *out.entry(j.state()).or_insert(0) += 1;
        }
        out
    }

    /// Cancels every unfinished job (shutdown past its grace period).
    pub fn cancel_all(&self) {
        for j in self.lock().by_id.values() {
            if !j.state().is_final() {
                j.cancel();
            }
        }
    }
}
