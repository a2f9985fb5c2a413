//! Uploaded meshes (`/v1/meshes`): content-addressed entries whose preparation runs in the
//! background, so pipelines can match many scans against one template without re-sending it.
//! [`MeshStore`] is the embedded backend's store; a shared backend rebuilds [`StoredMesh`]
//! entries from what it read ([`StoredMesh::from_parts`]).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use serde::Serialize;

use super::error::{AppError, Problem};
use super::time::{Timestamp, now};
use crate::mesh::MeshReport;
use crate::store::{CanonicalMesh, ShapeKey, key_hex};

/// Where an upload's preparation stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum MeshStatus {
    Preparing,
    Ready,
    Failed,
}

/// One uploaded mesh: the parsed mesh (kept so an evicted cache entry can be recomputed) and
/// the `k` it was prepared with.
pub struct StoredMesh {
    pub id: String,
    pub key: ShapeKey,
    pub mesh: CanonicalMesh,
    pub k: usize,
    pub created: Timestamp,
    state: Mutex<MeshState>,
}

struct MeshState {
    status: MeshStatus,
    /// The [`MeshReport`] as JSON (so a shared backend can store and return it as is).
    report: Option<serde_json::Value>,
    error: Option<Problem>,
}

/// The JSON view of a stored mesh.
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
#[schema(as = Mesh)]
pub struct MeshView {
    /// Content id (blake3 of the canonical mesh and preparation parameters).
    pub mesh_id: String,
    pub status: MeshStatus,
    pub n_vertices: usize,
    pub n_faces: usize,
    /// Eigenpairs the mesh is prepared with.
    pub k: usize,
    #[schema(format = DateTime)]
    pub created_at: String,
    /// The validation report, once `ready`.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<MeshReport>)]
    pub report: Option<serde_json::Value>,
    /// Why preparation failed, when `failed`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<Problem>,
}

impl StoredMesh {
    /// An entry as a backend read it back.
    #[allow(clippy::too_many_arguments)]
    pub fn from_parts(
        id: String,
        key: ShapeKey,
        mesh: CanonicalMesh,
        k: usize,
        created: Timestamp,
        status: MeshStatus,
        report: Option<serde_json::Value>,
        error: Option<Problem>,
    ) -> Self {
        Self {
            id,
            key,
            mesh,
            k,
            created,
            state: Mutex::new(MeshState {
                status,
                report,
                error,
            }),
        }
    }

    /// A new entry, preparing.
    pub fn preparing(key: ShapeKey, mesh: CanonicalMesh, k: usize) -> Self {
        Self::from_parts(
            key_hex(&key),
            key,
            mesh,
            k,
            now(),
            MeshStatus::Preparing,
            None,
            None,
        )
    }

    /// Status, report (JSON) and error now.
    pub fn snapshot(&self) -> (MeshStatus, Option<serde_json::Value>, Option<Problem>) {
        let s = self.lock();
        (s.status, s.report.clone(), s.error.clone())
    }

    pub fn status(&self) -> MeshStatus {
        self.lock().status
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, MeshState> {
        // A poisoned lock only means a panic elsewhere mid-update; the data is still usable.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Records the outcome of the background preparation.
    pub fn finish(&self, outcome: Result<MeshReport, AppError>) {
        let mut s = self.lock();
        match outcome {
            Ok(report) => {
                s.status = MeshStatus::Ready;
                s.report = serde_json::to_value(&report).ok();
            }
            Err(e) => {
                s.status = MeshStatus::Failed;
                s.error = Some(e.problem());
            }
        }
    }

    pub fn view(&self) -> MeshView {
        let s = self.lock();
        MeshView {
            mesh_id: self.id.clone(),
            status: s.status,
            n_vertices: self.mesh.mesh.n_vertices(),
            n_faces: self.mesh.mesh.n_faces(),
            k: self.k,
            created_at: self.created.rfc3339(),
            report: s.report.clone(),
            error: s.error.clone(),
        }
    }
}

/// All uploaded meshes, bounded in number.
pub struct MeshStore {
    map: Mutex<HashMap<String, Arc<StoredMesh>>>,
    max: usize,
}

impl MeshStore {
    pub fn new(max: usize) -> Self {
        Self {
            map: Mutex::new(HashMap::new()),
            max,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Arc<StoredMesh>>> {
        self.map.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn get(&self, id: &str) -> Option<Arc<StoredMesh>> {
        self.lock().get(id).cloned()
    }

    /// Inserts a new entry, or returns the existing one with this id (`false` = not new). A
    /// failed entry is replaced, so a retried upload prepares again.
    pub fn insert(
        &self,
        key: ShapeKey,
        mesh: CanonicalMesh,
        k: usize,
    ) -> Result<(Arc<StoredMesh>, bool), AppError> {
        let id = key_hex(&key);
        let mut map = self.lock();
        if let Some(e) = map.get(&id)
            && e.status() != MeshStatus::Failed
        {
            return Ok((e.clone(), false));
        }
        if map.len() >= self.max && !map.contains_key(&id) {
            metrics::counter!("pdcmatch_rejected_requests_total", "reason" => "mesh_store_full")
                .increment(1);
            return Err(AppError::overloaded(format!(
                "the mesh store holds its maximum of {} meshes; delete some first",
                self.max
            )));
        }
        let entry = Arc::new(StoredMesh::preparing(key, mesh, k));
        map.insert(id, entry.clone());
        Ok((entry, true))
    }

    pub fn remove(&self, id: &str) -> Option<Arc<StoredMesh>> {
        self.lock().remove(id)
    }

    pub fn len(&self) -> usize {
        self.lock().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
