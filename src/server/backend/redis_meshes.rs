//! Uploaded meshes in Redis: `mesh:{id}` is a hash of the canonical mesh bytes
//! ([`CanonicalMesh::encode`], checksummed), `k`, `created` (ms), `status`, the report or
//! error (JSON); the set `meshes` holds every id, bounding their number (`--max-meshes`).
//! Meshes do not expire; `DELETE /v1/meshes/{id}` removes them.

use std::sync::Arc;

use super::redis::{RedisBackend, damaged};
use crate::mesh::MeshReport;
use crate::server::error::{AppError, Problem};
use crate::server::meshes::{MeshStatus, StoredMesh};
use crate::server::time::{Timestamp, now};
use crate::store::{CanonicalMesh, ShapeKey, key_hex, parse_key};

/// Stores the entry unless a live one exists (0), or the store is full (-1). A failed entry, or
/// one left `preparing` for longer than ARGV[4] ms (its replica died), is replaced.
const INSERT: &str = r"
local s = redis.call('HGET', KEYS[1], 'status')
if s == 'preparing' then
  local created = tonumber(redis.call('HGET', KEYS[1], 'created') or '0')
  if tonumber(ARGV[3]) - created > tonumber(ARGV[4]) then s = 'failed' end
end
if s and s ~= 'failed' then return 0 end
if (not s) and redis.call('SCARD', KEYS[2]) >= tonumber(ARGV[2]) then return -1 end
redis.call('DEL', KEYS[1])
redis.call('HSET', KEYS[1], unpack(ARGV, 5))
redis.call('SADD', KEYS[2], ARGV[1])
return 1";

const FINISH: &str = r"
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
redis.call('HSET', KEYS[1], 'status', ARGV[1], ARGV[2], ARGV[3])
return 1";

const REMOVE: &str = r"
local n = redis.call('DEL', KEYS[1])
redis.call('SREM', KEYS[2], ARGV[1])
return n";

fn status_label(s: MeshStatus) -> &'static str {
    match s {
        MeshStatus::Preparing => "preparing",
        MeshStatus::Ready => "ready",
        MeshStatus::Failed => "failed",
    }
}

impl RedisBackend {
    fn set_key(&self) -> String {
        format!("{}meshes", self.settings.prefix)
    }

    pub(super) async fn insert_mesh_impl(
        &self,
        key: ShapeKey,
        mesh: CanonicalMesh,
        k: usize,
    ) -> Result<(Arc<StoredMesh>, bool), AppError> {
        let entry = Arc::new(StoredMesh::preparing(key, mesh, k));
        let id = entry.id.clone();
        let enc = entry.mesh.encode();
        // A `preparing` entry older than two hours was abandoned by its replica (preparation
        // is bounded by the request deadline, minutes at most).
        let stale_ms = 2 * 3_600_000u64;
        let mut args: Vec<Vec<u8>> = vec![
            id.clone().into_bytes(),
            self.max_meshes.to_string().into_bytes(),
            now().0.to_string().into_bytes(),
            stale_ms.to_string().into_bytes(),
        ];
        let fields: [(&str, Vec<u8>); 7] = [
            ("k", k.to_string().into_bytes()),
            ("created", entry.created.0.to_string().into_bytes()),
            ("status", b"preparing".to_vec()),
            ("mesh", enc.mesh),
            ("info", enc.info),
            ("sum", enc.checksum.into_bytes()),
            ("id", id.clone().into_bytes()),
        ];
        for (f, v) in fields {
            args.push(f.as_bytes().to_vec());
            args.push(v);
        }
        let keys = [self.key("mesh", &id), self.set_key()];
        for _ in 0..3 {
            let r: i64 = self.script("store mesh", INSERT, &keys, &args).await?;
            match r {
                1 => return Ok((entry, true)),
                -1 => {
                    metrics::counter!("pdcmatch_rejected_requests_total", "reason" => "mesh_store_full")
                        .increment(1);
                    return Err(AppError::overloaded(format!(
                        "the mesh store holds its maximum of {} meshes; delete some first",
                        self.max_meshes
                    )));
                }
                _ => {
                    if let Some(existing) = self.get_mesh_impl(&id).await? {
                        return Ok((existing, false));
                    }
                    // Deleted between the two calls: store it again.
                }
            }
        }
        Err(AppError::backend_unavailable(
            "the mesh was deleted and re-created concurrently; retry the upload",
        ))
    }

    pub(super) async fn get_mesh_impl(
        &self,
        id: &str,
    ) -> Result<Option<Arc<StoredMesh>>, AppError> {
        // Ids are content keys; anything else cannot exist (and is no Redis key to look up).
        let Some(key) = parse_key(id).filter(|k| key_hex(k) == id) else {
            return Ok(None);
        };
        let h = self.hgetall("get mesh", &self.key("mesh", id)).await?;
        if h.is_empty() {
            return Ok(None);
        }
        let bad = |why: &str| damaged("mesh", id, why);
        let field = |f: &str| h.get(f).map(Vec::as_slice).unwrap_or_default();
        let text = |f: &str| {
            std::str::from_utf8(field(f))
                .unwrap_or_default()
                .to_string()
        };
        let mesh = CanonicalMesh::decode(field("mesh"), field("info"), &text("sum"))
            .map_err(|e| bad(&e))?;
        let k: usize = text("k").parse().map_err(|_| bad("no valid k"))?;
        let status = match text("status").as_str() {
            "preparing" => MeshStatus::Preparing,
            "ready" => MeshStatus::Ready,
            "failed" => MeshStatus::Failed,
            _ => return Err(bad("no valid status")),
        };
        let report = match field("report") {
            [] => None,
            r => Some(serde_json::from_slice(r).map_err(|e| bad(&format!("report: {e}")))?),
        };
        let error: Option<Problem> = match field("error") {
            [] => None,
            r => Some(serde_json::from_slice(r).map_err(|e| bad(&format!("error: {e}")))?),
        };
        let created = Timestamp(text("created").parse().unwrap_or(0));
        Ok(Some(Arc::new(StoredMesh::from_parts(
            id.to_string(),
            key,
            mesh,
            k,
            created,
            status,
            report,
            error,
        ))))
    }

    pub(super) async fn finish_mesh_impl(
        &self,
        entry: &StoredMesh,
        outcome: Result<MeshReport, AppError>,
    ) -> Result<(), AppError> {
        entry.finish(outcome);
        let (status, report, error) = entry.snapshot();
        let (field, payload) = match (report, error) {
            (Some(r), _) => ("report", serde_json::to_vec(&r)),
            (None, Some(e)) => ("error", serde_json::to_vec(&e)),
            (None, None) => ("report", Ok(Vec::new())),
        };
        let payload = payload.map_err(|e| AppError::internal(e.to_string()))?;
        let args = [
            status_label(status).as_bytes().to_vec(),
            field.as_bytes().to_vec(),
            payload,
        ];
        let _: i64 = self
            .script("mesh status", FINISH, &[self.key("mesh", &entry.id)], &args)
            .await?;
        Ok(())
    }

    pub(super) async fn remove_mesh_impl(&self, id: &str) -> Result<Option<ShapeKey>, AppError> {
        let Some(key) = parse_key(id) else {
            return Ok(None);
        };
        let keys = [self.key("mesh", id), self.set_key()];
        let n: i64 = self
            .script("delete mesh", REMOVE, &keys, &[id.as_bytes().to_vec()])
            .await?;
        Ok((n > 0).then_some(key))
    }

    pub(super) async fn mesh_count_impl(&self) -> Result<usize, AppError> {
        let set = self.set_key();
        self.bounded("count meshes", |mut c| async move {
            redis::cmd("SCARD").arg(&set).query_async(&mut c).await
        })
        .await
    }
}
