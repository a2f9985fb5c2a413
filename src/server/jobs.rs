//! Asynchronous match jobs (`/v1/jobs`): the job record (state, progress, timestamps, result,
//! cancellation request) shared by both state backends ([`super::backend`]), and the in-memory
//! store of the embedded backend with its `Idempotency-Key` index. In memory, finished jobs are
//! kept for polling up to a bound, oldest forgotten first.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use axum::http::StatusCode;
use serde::Serialize;

use super::error::{AppError, Problem};
use super::time::{Timestamp, now};
use crate::response::MatchResponse;

/// The lifecycle of a job.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, serde::Deserialize, utoipa::ToSchema,
)]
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

    /// The state named by [`Self::label`].
    pub fn from_label(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|j| j.label() == s)
    }

    pub fn is_final(self) -> bool {
        matches!(self, Self::Succeeded | Self::Failed | Self::Cancelled)
    }
}

/// A job's result: the response itself (in memory) or its JSON as read back from a shared
/// backend; both serialize to the same `MatchResponse` JSON.
#[derive(Clone, Debug, Serialize)]
#[serde(untagged)]
pub enum JobResult {
    Native(Arc<MatchResponse>),
    Json(Arc<serde_json::Value>),
}

/// How a job ended, as decided by the replica that ran it.
#[derive(Clone, Debug)]
pub enum JobOutcome {
    Succeeded(Arc<MatchResponse>),
    Failed(Problem),
    Cancelled,
}

impl JobOutcome {
    /// A job whose cancellation was requested (its local flag set) and whose work stopped with
    /// `cancelled` is cancelled; any other error is a failure.
    pub fn from_result(r: Result<MatchResponse, AppError>, cancel_requested: bool) -> Self {
        match r {
            Ok(r) => Self::Succeeded(Arc::new(r)),
            Err(e) if cancel_requested && e.code == "cancelled" => Self::Cancelled,
            Err(e) => Self::Failed(e.problem()),
        }
    }

    pub fn state(&self) -> JobState {
        match self {
            Self::Succeeded(_) => JobState::Succeeded,
            Self::Failed(_) => JobState::Failed,
            Self::Cancelled => JobState::Cancelled,
        }
    }
}

/// One job as a backend stores it.
#[derive(Clone, Debug)]
pub struct JobRecord {
    pub id: String,
    /// blake3 of the request (an `Idempotency-Key` retry must send the same body).
    pub fingerprint: [u8; 32],
    pub state: JobState,
    pub stage: Option<String>,
    pub progress: f64,
    pub created: Timestamp,
    pub started: Option<Timestamp>,
    pub finished: Option<Timestamp>,
    /// `DELETE /v1/jobs/{id}` was called (the running replica stops at its next check).
    pub cancel_requested: bool,
    pub result: Option<JobResult>,
    pub error: Option<Problem>,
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
    pub stage: Option<String>,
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
    #[schema(value_type = Option<MatchResponse>)]
    pub result: Option<JobResult>,
    /// Why it failed, once `failed`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<Problem>,
}

impl JobRecord {
    /// A new queued job with a fresh id.
    pub fn new(fingerprint: [u8; 32]) -> Self {
        Self {
            id: uuid::Uuid::new_v4().simple().to_string(),
            fingerprint,
            state: JobState::Queued,
            stage: None,
            progress: 0.0,
            created: now(),
            started: None,
            finished: None,
            cancel_requested: false,
            result: None,
            error: None,
        }
    }

    /// A worker reached `stage`; the first call marks the job running. No-op once final.
    pub fn apply_stage(&mut self, stage: &str, progress: f64, at: Timestamp) {
        if self.state == JobState::Queued {
            self.state = JobState::Running;
            self.started = Some(at);
        }
        if self.state == JobState::Running {
            self.stage = Some(stage.to_string());
            self.progress = progress;
        }
    }

    /// Records the outcome unless the job is already final (`false` then: a second
    /// completion, e.g. of a job cancelled while queued, changes nothing).
    pub fn apply_finish(&mut self, outcome: JobOutcome, at: Timestamp) -> bool {
        if self.state.is_final() {
            return false;
        }
        self.state = outcome.state();
        self.finished = Some(at);
        self.stage = None;
        match outcome {
            JobOutcome::Succeeded(r) => {
                self.progress = 1.0;
                self.result = Some(JobResult::Native(r));
            }
            JobOutcome::Failed(p) => self.error = Some(p),
            JobOutcome::Cancelled => {}
        }
        true
    }

    /// Requests cancellation: a queued job is cancelled at once, a running one at its next
    /// check.
    pub fn apply_cancel(&mut self, at: Timestamp) {
        self.cancel_requested = true;
        if self.state == JobState::Queued {
            self.state = JobState::Cancelled;
            self.finished = Some(at);
        }
    }

    /// The same body (fingerprint) as the job of an `Idempotency-Key`, or a 422.
    pub fn check_fingerprint(&self, fingerprint: &[u8; 32]) -> Result<(), AppError> {
        if &self.fingerprint == fingerprint {
            Ok(())
        } else {
            Err(AppError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "idempotency_key_reused",
                "this Idempotency-Key was used with a different request body; send a new key",
            ))
        }
    }

    pub fn view(&self) -> JobView {
        JobView {
            id: self.id.clone(),
            status: self.state,
            progress: self.progress,
            stage: self.stage.clone(),
            created_at: self.created.rfc3339(),
            started_at: self.started.map(Timestamp::rfc3339),
            finished_at: self.finished.map(Timestamp::rfc3339),
            result: self.result.clone(),
            error: self.error.clone(),
        }
    }
}

/// The embedded backend's jobs plus the idempotency-key index.
pub struct JobStore {
    inner: Mutex<Jobs>,
    max_finished: usize,
}

#[derive(Default)]
struct Jobs {
    by_id: HashMap<String, JobRecord>,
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

    pub fn get(&self, id: &str) -> Option<JobRecord> {
        self.lock().by_id.get(id).cloned()
    }

    /// Applies `f` to the job `id` and returns what it returned (`None`: no such job).
    pub fn update<T>(&self, id: &str, f: impl FnOnce(&mut JobRecord) -> T) -> Option<T> {
        let mut jobs = self.lock();
        let out = jobs.by_id.get_mut(id).map(f);
        self.evict(&mut jobs);
        out
    }

    /// Creates a job, or returns the existing job of `idempotency_key` (`false` = not new).
    /// The same key with a different request body is a 422 problem.
    pub fn create(
        &self,
        fingerprint: [u8; 32],
        idempotency_key: Option<&str>,
    ) -> Result<(JobRecord, bool), AppError> {
        let mut jobs = self.lock();
        if let Some(key) = idempotency_key
            && let Some(existing) = jobs.by_key.get(key).and_then(|id| jobs.by_id.get(id))
        {
            existing.check_fingerprint(&fingerprint)?;
            return Ok((existing.clone(), false));
        }
        let job = JobRecord::new(fingerprint);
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
        let finished = jobs.by_id.values().filter(|j| j.state.is_final()).count();
        let mut excess = finished.saturating_sub(self.max_finished);
        let mut i = 0;
        while excess > 0 && i < jobs.order.len() {
            let id = jobs.order[i].clone();
            if jobs.by_id.get(&id).is_some_and(|j| j.state.is_final()) {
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
            *out.entry(j.state).or_insert(0) += 1;
        }
        out
    }
}
