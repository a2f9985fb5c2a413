//! Tenant scoping of what clients name: mesh ids, job ids and idempotency keys, translated
//! between what a client sees and what the state backend stores, above the backend (which
//! knows nothing of tenants).
//!
//! - **Meshes**: a client sees the content id (hex of the shape key, the same for everyone);
//!   the backend stores the entry under a key qualified by the tenant, so two tenants'
//!   uploads of one template are two entries (one tenant's `DELETE` leaves the other's), and
//!   another tenant's id names nothing of this tenant's.
//! - **Jobs**: a client sees `{id}.{tag}`, the tag a digest of the tenant and the backend's
//!   id; another tenant presenting it computes another tag, so the job is `404` to it.
//! - **Idempotency keys**: qualified by the tenant, so equal keys of two tenants are
//!   independent.
//!
//! The anonymous tenant (no `--api-keys-file`) maps everything to itself, as before tenants.

use super::auth::Tenant;
use crate::store::{ContentHasher, ShapeKey, key_hex, parse_key};

/// The backend key of `tenant`'s upload whose content key is `key`.
pub fn mesh_key(tenant: &Tenant, key: &ShapeKey) -> ShapeKey {
    if tenant.is_anonymous() {
        return *key;
    }
    let mut h = ContentHasher::new("pdcmatch-tenant-mesh-v1");
    h.u64(tenant.name().len() as u64)
        .bytes(tenant.name().as_bytes())
        .bytes(key);
    h.finish()
}

/// The backend id of the mesh a client of `tenant` names `id` (`None`: names nothing).
pub fn mesh_backend_id(tenant: &Tenant, id: &str) -> Option<String> {
    if tenant.is_anonymous() {
        return Some(id.to_string());
    }
    parse_key(id).map(|k| key_hex(&mesh_key(tenant, &k)))
}

/// The content key a client's mesh id names (to drop its prepared shape), if it is one.
pub fn mesh_content_key(id: &str) -> Option<ShapeKey> {
    parse_key(id)
}

fn job_tag(tenant: &Tenant, id: &str) -> String {
    let mut h = ContentHasher::new("pdcmatch-tenant-job-v1");
    h.u64(tenant.name().len() as u64)
        .bytes(tenant.name().as_bytes())
        .bytes(id.as_bytes());
    key_hex(&h.finish())[..16].to_string()
}

/// The job id `tenant`'s client sees for the backend's job `id`.
pub fn job_client_id(tenant: &Tenant, id: &str) -> String {
    if tenant.is_anonymous() {
        return id.to_string();
    }
    format!("{id}.{}", job_tag(tenant, id))
}

/// The backend id of the job a client of `tenant` names `id` (`None`: not this tenant's).
pub fn job_backend_id(tenant: &Tenant, id: &str) -> Option<String> {
    if tenant.is_anonymous() {
        return Some(id.to_string());
    }
    let (backend, tag) = id.rsplit_once('.')?;
    (job_tag(tenant, backend) == tag).then(|| backend.to_string())
}

/// The idempotency key the backend stores for `tenant`'s `key`.
pub fn idempotency_key(tenant: &Tenant, key: &str) -> String {
    if tenant.is_anonymous() {
        key.to_string()
    } else {
        format!("{}\u{1f}{key}", tenant.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(name: &str) -> Tenant {
        Tenant(std::sync::Arc::from(name))
    }

    #[test]
    fn anonymous_is_identity_and_tenants_are_disjoint() {
        let anon = Tenant::anonymous();
        let key = [7u8; 32];
        assert_eq!(mesh_key(&anon, &key), key);
        assert_eq!(job_client_id(&anon, "abc"), "abc");
        assert_eq!(job_backend_id(&anon, "abc").as_deref(), Some("abc"));
        assert_eq!(idempotency_key(&anon, "k"), "k");

        let (a, b) = (t("a"), t("b"));
        assert_ne!(mesh_key(&a, &key), mesh_key(&b, &key));
        assert_ne!(mesh_key(&a, &key), key);
        let id = key_hex(&key);
        assert_ne!(mesh_backend_id(&a, &id), mesh_backend_id(&b, &id));
        assert_eq!(mesh_backend_id(&a, "not-hex"), None);

        let seen = job_client_id(&a, "j1");
        assert_eq!(job_backend_id(&a, &seen).as_deref(), Some("j1"));
        assert_eq!(job_backend_id(&b, &seen), None);
        assert_eq!(job_backend_id(&a, "j1"), None);
        assert_ne!(idempotency_key(&a, "k"), idempotency_key(&b, "k"));
    }
}
