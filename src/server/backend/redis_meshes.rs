//! Uploaded meshes in Redis: `mesh:{id}` is a hash of the canonical mesh bytes
//! ([`CanonicalMesh::encode`], checksummed), `k`, `created` (ms), `status`, the report or
//! error (JSON), `owner` (the tenant) and `bytes` (what it counts against the owner's quota,
//! [`mesh_bytes`]). Each use (store, read) pushes its expiry back by `--mesh-ttl-s` (`PEXPIRE`,
//! Redis's clock). The sorted set `meshes:expiry` holds every id scored by its expiry (ms; never:
//! 2^52), bounding their number (`--max-meshes`); each owner's `owner:{tenant}:meshes` (same
//! scores) and `owner:{tenant}:bytes` (id -> bytes) bound its quota. Entries past their score
//! are dropped from the sets by the next store (their hashes expired by themselves), so
//! expired meshes free their slots. The scripts reach keys they compute from the prefix (the
//! owner's), so this needs a single Redis primary, as the shape cache does.

use std::sync::Arc;

use super::redis::{RedisBackend, damaged};
use crate::mesh::MeshReport;
use crate::server::error::{AppError, Problem};
use crate::server::mesh_quota::mesh_bytes;
use crate::server::meshes::{MeshStatus, StoredMesh};
use crate::server::time::Timestamp;
use crate::store::{CanonicalMesh, ShapeKey, key_hex, parse_key};

/// Shared by the scripts: the time on Redis's clock (ms) and the expiry score of a use now.
const CLOCK: &str = r"
local t = redis.call('TIME')
local now = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
local ttl = tonumber(ARGV[1])
local score = 4503599627370496
if ttl > 0 then score = now + ttl end
";

/// KEYS: mesh, meshes:expiry, owner meshes, owner bytes. ARGV: ttl ms, id, max meshes, stale
/// ms, tenant max meshes, tenant max bytes, bytes, then the hash's fields and values. Returns
/// `{code, count, bytes}`: 1 stored, 0 a live entry exists (its expiry pushed back), -1 the
/// store is full, -2 over the owner's quota (with its count and bytes). A failed entry, or one
/// left `preparing` for longer than the stale time (its replica died), is replaced.
const INSERT: &str = r"
redis.call('ZREMRANGEBYSCORE', KEYS[2], '-inf', '(' .. now)
local gone = redis.call('ZRANGEBYSCORE', KEYS[3], '-inf', '(' .. now)
for _, g in ipairs(gone) do redis.call('HDEL', KEYS[4], g) end
redis.call('ZREMRANGEBYSCORE', KEYS[3], '-inf', '(' .. now)
local s = redis.call('HGET', KEYS[1], 'status')
if s == 'preparing' then
  local created = tonumber(redis.call('HGET', KEYS[1], 'created') or '0')
  if now - created > tonumber(ARGV[4]) then s = 'failed' end
end
if s and s ~= 'failed' then
  if ttl > 0 then redis.call('PEXPIRE', KEYS[1], ttl) end
  redis.call('ZADD', KEYS[2], score, ARGV[2])
  redis.call('ZADD', KEYS[3], score, ARGV[2])
  return {0, 0, 0}
end
local count = redis.call('ZCARD', KEYS[3])
if redis.call('ZSCORE', KEYS[3], ARGV[2]) then count = count - 1 end
local bytes = 0
for _, b in ipairs(redis.call('HVALS', KEYS[4])) do bytes = bytes + tonumber(b) end
bytes = bytes - tonumber(redis.call('HGET', KEYS[4], ARGV[2]) or '0')
if count >= tonumber(ARGV[5]) or bytes + tonumber(ARGV[7]) > tonumber(ARGV[6]) then
  return {-2, count, bytes}
end
if (not redis.call('ZSCORE', KEYS[2], ARGV[2])) and redis.call('ZCARD', KEYS[2]) >= tonumber(ARGV[3]) then
  return {-1, 0, 0}
end
redis.call('DEL', KEYS[1])
redis.call('HSET', KEYS[1], unpack(ARGV, 8))
if ttl > 0 then redis.call('PEXPIRE', KEYS[1], ttl) end
redis.call('ZADD', KEYS[2], score, ARGV[2])
redis.call('ZADD', KEYS[3], score, ARGV[2])
redis.call('HSET', KEYS[4], ARGV[2], ARGV[7])
return {1, 0, 0}";

/// KEYS: mesh, meshes:expiry. ARGV: ttl ms, id, prefix, `1` for the whole hash or `0` for all
/// but the mesh body (`mesh`, `info`, `sum`: the caller holds it, see [`super::mesh_bodies`]).
/// The fields and values as `HGETALL` returns them (empty: missing or expired), the expiry
/// pushed back.
const GET: &str = r"
local h = {}
if ARGV[4] == '1' then
  h = redis.call('HGETALL', KEYS[1])
else
  local names = {'k', 'created', 'status', 'report', 'error', 'owner'}
  local v = redis.call('HMGET', KEYS[1], unpack(names))
  if v[3] then
    for i, n in ipairs(names) do
      if v[i] then h[#h + 1] = n; h[#h + 1] = v[i] end
    end
  end
end
if #h == 0 then return h end
if ttl > 0 then redis.call('PEXPIRE', KEYS[1], ttl) end
redis.call('ZADD', KEYS[2], score, ARGV[2])
local owner = redis.call('HGET', KEYS[1], 'owner')
if owner then redis.call('ZADD', ARGV[3] .. 'owner:' .. owner .. ':meshes', score, ARGV[2]) end
return h";

const FINISH: &str = r"
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
redis.call('HSET', KEYS[1], 'status', ARGV[1], ARGV[2], ARGV[3])
return 1";

/// KEYS: mesh, meshes:expiry. ARGV: id, prefix.
const REMOVE: &str = r"
local owner = redis.call('HGET', KEYS[1], 'owner')
local n = redis.call('DEL', KEYS[1])
redis.call('ZREM', KEYS[2], ARGV[1])
if owner then
  redis.call('ZREM', ARGV[2] .. 'owner:' .. owner .. ':meshes', ARGV[1])
  redis.call('HDEL', ARGV[2] .. 'owner:' .. owner .. ':bytes', ARGV[1])
end
return n";

fn status_label(s: MeshStatus) -> &'static str {
    match s {
        MeshStatus::Preparing => "preparing",
        MeshStatus::Ready => "ready",
        MeshStatus::Failed => "failed",
    }
}

impl RedisBackend {
    fn expiry_key(&self) -> String {
        format!("{}meshes:expiry", self.settings.prefix)
    }

    fn owner_key(&self, owner: &str, what: &str) -> String {
        format!("{}owner:{owner}:{what}", self.settings.prefix)
    }

    fn ttl_arg(&self) -> Vec<u8> {
        self.meshes.ttl_ms().to_string().into_bytes()
    }

    pub(super) async fn insert_mesh_impl(
        &self,
        owner: &str,
        key: ShapeKey,
        mesh: CanonicalMesh,
        k: usize,
    ) -> Result<(Arc<StoredMesh>, bool), AppError> {
        let entry = Arc::new(StoredMesh::preparing(key, mesh, k));
        let id = entry.id.clone();
        let bytes = mesh_bytes(&entry.mesh);
        let enc = entry.mesh.encode();
        // A `preparing` entry older than two hours was abandoned by its replica (preparation
        // is bounded by the request deadline, minutes at most).
        let stale_ms = 2 * 3_600_000u64;
        let limits = &self.meshes;
        let mut args: Vec<Vec<u8>> = vec![
            self.ttl_arg(),
            id.clone().into_bytes(),
            limits.max_meshes.to_string().into_bytes(),
            stale_ms.to_string().into_bytes(),
            limits.tenant_max_meshes.to_string().into_bytes(),
            limits.tenant_max_bytes.to_string().into_bytes(),
            bytes.to_string().into_bytes(),
        ];
        let fields: [(&str, Vec<u8>); 9] = [
            ("k", k.to_string().into_bytes()),
            ("created", entry.created.0.to_string().into_bytes()),
            ("status", b"preparing".to_vec()),
            ("mesh", enc.mesh),
            ("info", enc.info),
            ("sum", enc.checksum.into_bytes()),
            ("id", id.clone().into_bytes()),
            ("owner", owner.as_bytes().to_vec()),
            ("bytes", bytes.to_string().into_bytes()),
        ];
        for (f, v) in fields {
            args.push(f.as_bytes().to_vec());
            args.push(v);
        }
        let keys = [
            self.key("mesh", &id),
            self.expiry_key(),
            self.owner_key(owner, "meshes"),
            self.owner_key(owner, "bytes"),
        ];
        let script = format!("{CLOCK}{INSERT}");
        for _ in 0..3 {
            let r: (i64, u64, u64) = self.script("store mesh", &script, &keys, &args).await?;
            match r {
                (1, _, _) => {
                    self.bodies.insert(&id, &entry.mesh);
                    return Ok((entry, true));
                }
                (-1, _, _) => return Err(limits.store_full()),
                (-2, count, used) => {
                    limits.check_tenant(owner, count as usize, used, bytes)?;
                    // Within the quota by now (a delete meanwhile): try again.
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
        let keys = [self.key("mesh", id), self.expiry_key()];
        let known = self.bodies.get(id);
        let args = [
            self.ttl_arg(),
            id.as_bytes().to_vec(),
            self.settings.prefix.as_bytes().to_vec(),
            if known.is_some() { b"0" } else { b"1" }.to_vec(),
        ];
        let h: std::collections::HashMap<String, Vec<u8>> = self
            .script("get mesh", &format!("{CLOCK}{GET}"), &keys, &args)
            .await?;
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
        let mesh = match known {
            Some(m) => CanonicalMesh::clone(&m),
            None => {
                let m = CanonicalMesh::decode(field("mesh"), field("info"), &text("sum"))
                    .map_err(|e| bad(&e))?;
                self.bodies.insert(id, &m);
                m
            }
        };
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
        let keys = [self.key("mesh", id), self.expiry_key()];
        let args = [
            id.as_bytes().to_vec(),
            self.settings.prefix.as_bytes().to_vec(),
        ];
        let n: i64 = self.script("delete mesh", REMOVE, &keys, &args).await?;
        Ok((n > 0).then_some(key))
    }

    pub(super) async fn mesh_count_impl(&self) -> Result<usize, AppError> {
        let set = self.expiry_key();
        let now = crate::server::time::now().0;
        self.bounded("count meshes", |mut c| async move {
            redis::cmd("ZCOUNT")
                .arg(&set)
                .arg(now)
                .arg("+inf")
                .query_async(&mut c)
                .await
        })
        .await
    }
}
