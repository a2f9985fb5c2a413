//! Uploaded meshes (`/v1/meshes`): content-addressed entries whose preparation runs in the
//! background, so pipelines can match many scans against one template without re-sending it.
//! [`MeshStore`] is the embedded backend's store (quotas and expiry: [`super::mesh_quota`]); a
//! shared backend rebuilds [`StoredMesh`] entries from what it read
//! ([`StoredMesh::from_parts`]).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use serde::Serialize;

use super::error::{AppError, Problem};
use super::mesh_quota::{MeshLimits, mesh_bytes};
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

/// One entry of [`MeshStore`]: the mesh, whose upload it is, what it counts, when it expires.
struct Slot {
    entry: Arc<StoredMesh>,
    owner: Arc<str>,
    bytes: u64,
    expires: Option<std::time::Instant>,
}

/// All uploaded meshes of the embedded backend, under [`MeshLimits`]: quotas per owner (the
/// tenant), a bound on all of them, and an expiry refreshed by every use.
pub struct MeshStore {
    map: Mutex<HashMap<String, Slot>>,
    limits: MeshLimits,
}

impl MeshStore {
    pub fn new(limits: MeshLimits) -> Self {
        Self {
            map: Mutex::new(HashMap::new()),
            limits,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Slot>> {
        self.map.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn expiry(&self) -> Option<std::time::Instant> {
        self.limits.ttl.map(|t| std::time::Instant::now() + t)
    }

    /// Forgets the expired entries.
    fn purge(map: &mut HashMap<String, Slot>) {
        let now = std::time::Instant::now();
        map.retain(|_, s| s.expires.is_none_or(|e| e > now));
    }

    /// The entry `id`, its expiry pushed back (a use); `None` when missing or expired.
    pub fn get(&self, id: &str) -> Option<Arc<StoredMesh>> {
        let expires = self.expiry();
        let mut map = self.lock();
        let now = std::time::Instant::now();
        let slot = map.get_mut(id)?;
        if slot.expires.is_some_and(|e| e <= now) {
            map.remove(id);
            return None;
        }
        slot.expires = expires;
        Some(slot.entry.clone())
    }

    /// Inserts a new entry of `owner`, or returns the existing one with this id (`false` = not
    /// new; its expiry is pushed back). A failed entry is replaced, so a retried upload
    /// prepares again. Over the owner's quota: `quota_exceeded`; the store full: `overloaded`.
    pub fn insert(
        &self,
        owner: &str,
        key: ShapeKey,
        mesh: CanonicalMesh,
        k: usize,
    ) -> Result<(Arc<StoredMesh>, bool), AppError> {
        let id = key_hex(&key);
        let bytes = mesh_bytes(&mesh);
        let expires = self.expiry();
        let mut map = self.lock();
        Self::purge(&mut map);
        if let Some(s) = map.get_mut(&id)
            && s.entry.status() != MeshStatus::Failed
        {
            s.expires = expires;
            return Ok((s.entry.clone(), false));
        }
        // A failed entry being replaced does not count against its own replacement.
        let (count, used) = map
            .iter()
            .filter(|(i, s)| &*s.owner == owner && **i != id)
            .fold((0usize, 0u64), |(n, b), (_, s)| (n + 1, b + s.bytes));
        self.limits.check_tenant(owner, count, used, bytes)?;
        if map.len() >= self.limits.max_meshes && !map.contains_key(&id) {
            return Err(self.limits.store_full());
        }
        let entry = Arc::new(StoredMesh::preparing(key, mesh, k));
        let slot = Slot {
            entry: entry.clone(),
            owner: Arc::from(owner),
            bytes,
            expires,
        };
        map.insert(id, slot);
        Ok((entry, true))
    }

    pub fn remove(&self, id: &str) -> Option<Arc<StoredMesh>> {
        self.lock().remove(id).map(|s| s.entry)
    }

    /// Entries stored (expired ones are forgotten first).
    pub fn len(&self) -> usize {
        let mut map = self.lock();
        Self::purge(&mut map);
        map.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, Instant};

    use super::*;

    fn mesh() -> CanonicalMesh {
        CanonicalMesh {
            mesh: crate::shapes::torus(8, 4, 1.0, 0.4),
            info: Default::default(),
        }
    }

    fn set_expiry(store: &MeshStore, id: &str, at: Instant) {
        store
            .lock()
            .get_mut(id)
            .map(|s| s.expires = Some(at))
            .unwrap();
    }

    #[test]
    fn uses_push_the_expiry_back_and_expired_entries_free_their_slot() {
        let ttl = Duration::from_secs(600);
        let store = MeshStore::new(MeshLimits {
            max_meshes: 10,
            tenant_max_meshes: 1,
            tenant_max_bytes: u64::MAX,
            ttl: Some(ttl),
        });
        let (a, new) = store.insert("t", [1; 32], mesh(), 8).unwrap();
        assert!(new);
        // A get is a use: an entry about to expire gets the whole TTL again.
        set_expiry(&store, &a.id, Instant::now() + Duration::from_secs(1));
        assert!(store.get(&a.id).is_some());
        let left = store.lock()[&a.id].expires.unwrap() - Instant::now();
        assert!(left > ttl / 2, "expiry not pushed back: {left:?}");
        // The owner's quota is full; another owner's is not.
        let Err(e) = store.insert("t", [2; 32], mesh(), 8) else {
            panic!("a second mesh of owner t is over its quota of one");
        };
        assert_eq!(e.code, "quota_exceeded");
        assert!(store.insert("u", [2; 32], mesh(), 8).is_ok());
        // Expired: gone, and its slot counts no more.
        set_expiry(&store, &a.id, Instant::now() - Duration::from_millis(1));
        assert!(store.get(&a.id).is_none());
        assert!(store.insert("t", [3; 32], mesh(), 8).unwrap().1);
        assert_eq!(store.len(), 2);
    }
}
