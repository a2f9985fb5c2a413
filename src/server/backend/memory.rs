//! The embedded backend: meshes and jobs in this process's memory (lost on restart, invisible
//! to other replicas). The default when no `--redis-url` is given.

use std::collections::HashMap;
use std::sync::Arc;

use super::{BoxFut, StateBackend};
use crate::mesh::MeshReport;
use crate::server::error::AppError;
use crate::server::jobs::{JobOutcome, JobRecord, JobState, JobStore};
use crate::server::mesh_quota::MeshLimits;
use crate::server::meshes::{MeshStore, StoredMesh};
use crate::server::time::now;
use crate::store::{CanonicalMesh, ShapeKey};

/// Meshes and jobs in memory.
pub struct MemoryBackend {
    meshes: MeshStore,
    jobs: JobStore,
}

impl MemoryBackend {
    pub fn new(limits: MeshLimits, max_finished_jobs: usize) -> Self {
        Self {
            meshes: MeshStore::new(limits),
            jobs: JobStore::new(max_finished_jobs),
        }
    }
}

fn ready<'a, T: Send + 'a>(r: Result<T, AppError>) -> BoxFut<'a, T> {
    Box::pin(std::future::ready(r))
}

impl StateBackend for MemoryBackend {
    fn kind(&self) -> &'static str {
        "memory"
    }

    fn shared(&self) -> bool {
        false
    }

    fn ping(&self) -> BoxFut<'_, ()> {
        ready(Ok(()))
    }

    fn insert_mesh<'a>(
        &'a self,
        owner: &'a str,
        key: ShapeKey,
        mesh: CanonicalMesh,
        k: usize,
    ) -> BoxFut<'a, (Arc<StoredMesh>, bool)> {
        ready(self.meshes.insert(owner, key, mesh, k))
    }

    fn get_mesh<'a>(&'a self, id: &'a str) -> BoxFut<'a, Option<Arc<StoredMesh>>> {
        ready(Ok(self.meshes.get(id)))
    }

    fn finish_mesh<'a>(
        &'a self,
        entry: &'a StoredMesh,
        outcome: Result<MeshReport, AppError>,
    ) -> BoxFut<'a, ()> {
        entry.finish(outcome);
        ready(Ok(()))
    }

    fn remove_mesh<'a>(&'a self, id: &'a str) -> BoxFut<'a, Option<ShapeKey>> {
        ready(Ok(self.meshes.remove(id).map(|m| m.key)))
    }

    fn mesh_count(&self) -> BoxFut<'_, usize> {
        ready(Ok(self.meshes.len()))
    }

    fn create_job<'a>(
        &'a self,
        fingerprint: [u8; 32],
        idempotency_key: Option<&'a str>,
    ) -> BoxFut<'a, (JobRecord, bool)> {
        ready(self.jobs.create(fingerprint, idempotency_key))
    }

    fn get_job<'a>(&'a self, id: &'a str) -> BoxFut<'a, Option<JobRecord>> {
        ready(Ok(self.jobs.get(id)))
    }

    fn set_job_stage<'a>(&'a self, id: &'a str, stage: &'a str, progress: f64) -> BoxFut<'a, ()> {
        self.jobs
            .update(id, |j| j.apply_stage(stage, progress, now()));
        ready(Ok(()))
    }

    fn finish_job<'a>(&'a self, id: &'a str, outcome: JobOutcome) -> BoxFut<'a, bool> {
        let written = self.jobs.update(id, |j| j.apply_finish(outcome, now()));
        ready(Ok(written.unwrap_or(false)))
    }

    fn cancel_job<'a>(&'a self, id: &'a str) -> BoxFut<'a, Option<JobRecord>> {
        ready(Ok(self.jobs.update(id, |j| {
            j.apply_cancel(now());
            j.clone()
        })))
    }

    fn cancel_requested<'a>(&'a self, id: &'a str) -> BoxFut<'a, bool> {
        ready(Ok(self.jobs.get(id).is_none_or(|j| j.cancel_requested)))
    }

    fn discard_job<'a>(&'a self, id: &'a str, _key: Option<&'a str>) -> BoxFut<'a, ()> {
        self.jobs.discard(id);
        ready(Ok(()))
    }

    fn job_counts(&self) -> BoxFut<'_, Option<HashMap<JobState, usize>>> {
        ready(Ok(Some(self.jobs.counts())))
    }
}
