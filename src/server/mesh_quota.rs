//! Bounds on uploaded meshes (`POST /v1/meshes`), the same in every backend: a quota per
//! tenant (meshes and bytes, `--tenant-max-meshes`, `--tenant-max-mesh-bytes`), a bound on the
//! whole store (`--max-meshes`), and an expiry (`--mesh-ttl-s`): a mesh not used for that long
//! (uploaded, read, or named by a match or job) is forgotten.
//!
//! A tenant over its quota gets `409 quota_exceeded`: retrying cannot help, deleting meshes
//! (or waiting for unused ones to expire) does. The store as a whole full (several tenants'
//! uploads) stays `503 overloaded`.

use std::time::Duration;

use axum::http::StatusCode;

use super::error::AppError;
use crate::store::CanonicalMesh;

/// The bounds every backend applies to uploads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MeshLimits {
    /// Meshes stored at once, all tenants together.
    pub max_meshes: usize,
    /// Meshes one tenant may store.
    pub tenant_max_meshes: usize,
    /// Bytes ([`mesh_bytes`]) of the meshes one tenant may store.
    pub tenant_max_bytes: u64,
    /// A mesh unused for this long is forgotten; `None`: kept until deleted.
    pub ttl: Option<Duration>,
}

impl MeshLimits {
    /// `max_meshes` in all, no per-tenant bound below it, no expiry.
    pub fn unbounded(max_meshes: usize) -> Self {
        Self {
            max_meshes,
            tenant_max_meshes: max_meshes,
            tenant_max_bytes: u64::MAX,
            ttl: None,
        }
    }

    /// The expiry in milliseconds (0: none), as the Redis scripts take it.
    pub fn ttl_ms(&self) -> u64 {
        self.ttl.map_or(0, |t| (t.as_millis() as u64).max(1))
    }

    /// Whether one more mesh of `new_bytes` fits a tenant that stores `count` meshes of
    /// `bytes` in all; else the `quota_exceeded` error for `tenant`.
    pub fn check_tenant(
        &self,
        tenant: &str,
        count: usize,
        bytes: u64,
        new_bytes: u64,
    ) -> Result<(), AppError> {
        let too_many = count >= self.tenant_max_meshes;
        if !too_many && bytes.saturating_add(new_bytes) <= self.tenant_max_bytes {
            return Ok(());
        }
        metrics::counter!("pdcmatch_rejected_requests_total", "reason" => "mesh_quota")
            .increment(1);
        let (who, verb) = if tenant.is_empty() {
            ("the uploads".to_string(), "store")
        } else {
            (format!("tenant {tenant}"), "stores")
        };
        let what = if too_many {
            format!(
                "{who} already {verb} {count} meshes, the quota (--tenant-max-meshes {})",
                self.tenant_max_meshes
            )
        } else {
            format!(
                "{who} {verb} {bytes} bytes of meshes and this one is {new_bytes} more, over \
                 the quota (--tenant-max-mesh-bytes {})",
                self.tenant_max_bytes
            )
        };
        let expiry = match self.ttl {
            Some(t) => format!(" or let unused ones expire (after {} s)", t.as_secs()),
            None => String::new(),
        };
        Err(quota_exceeded(format!(
            "{what}; delete meshes no longer needed (DELETE /v1/meshes/{{id}}){expiry}, then \
             upload again"
        )))
    }

    /// The error of a full store (all tenants together).
    pub fn store_full(&self) -> AppError {
        metrics::counter!("pdcmatch_rejected_requests_total", "reason" => "mesh_store_full")
            .increment(1);
        AppError::overloaded(format!(
            "the mesh store holds its maximum of {} meshes (--max-meshes); retry once meshes \
             were deleted or expired",
            self.max_meshes
        ))
    }
}

/// `409 quota_exceeded`.
pub fn quota_exceeded(detail: impl Into<String>) -> AppError {
    AppError::new(StatusCode::CONFLICT, "quota_exceeded", detail)
}

/// The bytes a stored mesh counts against its tenant's quota: its positions (3 f64) and
/// faces (3 u32), as stored.
pub fn mesh_bytes(mesh: &CanonicalMesh) -> u64 {
    let m = &mesh.mesh;
    (m.n_vertices() as u64) * 24 + (m.n_faces() as u64) * 12
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tenant_quota_counts_meshes_and_bytes() {
        let l = MeshLimits {
            max_meshes: 10,
            tenant_max_meshes: 2,
            tenant_max_bytes: 100,
            ttl: Some(Duration::from_secs(60)),
        };
        assert!(l.check_tenant("a", 1, 50, 50).is_ok());
        let e = l.check_tenant("a", 2, 0, 1).unwrap_err();
        assert_eq!((e.status.as_u16(), e.code), (409, "quota_exceeded"));
        assert!(e.detail.contains("tenant a") && e.detail.contains("--tenant-max-meshes 2"));
        assert!(e.detail.contains("expire (after 60 s)"), "{}", e.detail);
        let e = l.check_tenant("", 1, 60, 41).unwrap_err();
        assert!(
            e.detail.contains("--tenant-max-mesh-bytes 100"),
            "{}",
            e.detail
        );
        assert_eq!(l.ttl_ms(), 60_000);
        assert_eq!(MeshLimits::unbounded(5).ttl_ms(), 0);
    }
}
