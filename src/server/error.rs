//! Every error the service returns, as RFC 9457 `application/problem+json` with a stable `code`.
//!
//! Client mistakes are 4xx, overload and draining are 503 with `Retry-After`, and only faults
//! of the service itself are 500. Each library error variant is mapped explicitly so a new
//! variant is a compile error here rather than a silent 500.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use crate::matcher::MatchError;
use crate::mesh::MeshError;
use crate::prepare::PrepareError;
use crate::spectral::SpectralError;

/// Seconds a client should wait before retrying after a 503.
pub const RETRY_AFTER_S: u64 = 1;

/// The longest `detail` a problem carries, in characters: enough for any message of ours,
/// short enough that echoed client input (an unknown field name, a part name) stays small.
pub const MAX_DETAIL_CHARS: usize = 400;

/// HTTP 499 (client closed request): used for work cancelled on purpose.
const CANCELLED_STATUS: u16 = 499;

/// A service error: HTTP status, stable machine-readable code and a human-readable detail.
#[derive(Clone, Debug, PartialEq)]
pub struct AppError {
    pub status: StatusCode,
    pub code: &'static str,
    pub detail: String,
}

/// Every `code` a problem can carry; the OpenAPI `Problem` schema lists exactly these.
pub const CODES: [&str; 20] = [
    "unsupported_format",
    "invalid_mesh",
    "mesh_too_large",
    "payload_too_large",
    "bad_request",
    "unsupported_media_type",
    "overloaded",
    "deadline_exceeded",
    "not_found",
    "cancelled",
    "internal",
    "invalid_input",
    "numerical_failure",
    "idempotency_key_reused",
    "backend_unavailable",
    "method_not_allowed",
    "unauthorized",
    "rate_limited",
    "quota_exceeded",
    "request_timeout",
];

/// An RFC 9457 problem document (`application/problem+json`; also stored in failed jobs and
/// meshes).
#[derive(Clone, Debug, Serialize, serde::Deserialize, PartialEq, utoipa::ToSchema)]
#[schema(example = json!({
    "type": "https://pdcmatch.dev/problems/not_found",
    "title": "Not Found",
    "status": 404,
    "code": "not_found",
    "detail": "no mesh with id 3f9a..."
}))]
pub struct Problem {
    /// `https://pdcmatch.dev/problems/{code}`.
    #[serde(rename = "type")]
    pub kind: String,
    /// The HTTP reason phrase of `status`.
    pub title: String,
    /// The HTTP status (499 for work cancelled on request).
    pub status: u16,
    /// Stable machine-readable error code.
    #[schema(schema_with = code_schema)]
    pub code: String,
    /// Human-readable detail (not stable; do not parse).
    pub detail: String,
}

/// The `code` property: a string enum of [`CODES`] (the field is a `String` so stored
/// problems deserialize without a closed Rust enum).
fn code_schema() -> utoipa::openapi::Object {
    utoipa::openapi::ObjectBuilder::new()
        .schema_type(utoipa::openapi::schema::Type::String)
        .enum_values(Some(CODES))
        .description(Some("Stable machine-readable error code."))
        .build()
}

impl AppError {
    pub fn new(status: StatusCode, code: &'static str, detail: impl Into<String>) -> Self {
        // A code missing from `CODES` would be undocumented in /openapi.json.
        debug_assert!(CODES.contains(&code), "undocumented problem code {code}");
        Self {
            status,
            code,
            detail: client_safe(&detail.into()),
        }
    }

    pub fn bad_request(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "bad_request", detail)
    }

    pub fn not_found(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not_found", detail)
    }

    pub fn overloaded(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::SERVICE_UNAVAILABLE, "overloaded", detail)
    }

    /// The shared state backend (Redis) is unreachable or too slow: 503 with `Retry-After`.
    pub fn backend_unavailable(detail: impl Into<String>) -> Self {
        Self::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "backend_unavailable",
            detail,
        )
    }

    pub fn payload_too_large(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large", detail)
    }

    pub fn mesh_too_large(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::PAYLOAD_TOO_LARGE, "mesh_too_large", detail)
    }

    pub fn unsupported_media_type(detail: impl Into<String>) -> Self {
        Self::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            detail,
        )
    }

    pub fn deadline_exceeded(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::GATEWAY_TIMEOUT, "deadline_exceeded", detail)
    }

    pub fn cancelled(detail: impl Into<String>) -> Self {
        let status = StatusCode::from_u16(CANCELLED_STATUS).unwrap_or(StatusCode::CONFLICT);
        Self::new(status, "cancelled", detail)
    }

    pub fn internal(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", detail)
    }

    /// The problem document for this error.
    pub fn problem(&self) -> Problem {
        Problem {
            kind: format!("https://pdcmatch.dev/problems/{}", self.code),
            title: self
                .status
                .canonical_reason()
                .unwrap_or("Client Closed Request")
                .to_string(),
            status: self.status.as_u16(),
            code: self.code.to_string(),
            detail: self.detail.clone(),
        }
    }
}

/// What of an error message may reach a client: the message lines before any backtrace (a
/// library error's `Display` can append one when `RUST_BACKTRACE` is set), joined on one line,
/// with file-system paths replaced by `<path>`, at most [`MAX_DETAIL_CHARS`] characters.
pub fn client_safe(message: &str) -> String {
    let mut out = String::new();
    for line in message.lines().map(str::trim).filter(|l| !l.is_empty()) {
        if is_backtrace_line(line) {
            break;
        }
        if !out.is_empty() {
            out.push_str("; ");
        }
        out.push_str(line);
    }
    let redacted: Vec<String> = out
        .split(' ')
        .map(|w| {
            if looks_like_path(w) {
                "<path>".to_string()
            } else {
                w.to_string()
            }
        })
        .collect();
    let out = redacted.join(" ");
    match out.char_indices().nth(MAX_DETAIL_CHARS) {
        Some((cut, _)) => format!("{}…", &out[..cut]),
        None => out,
    }
}

/// A line that starts a backtrace or a list of causes (`stack backtrace:`, `   0: frame`,
/// `at src/x.rs:1:2`, anyhow's `Caused by:`).
fn is_backtrace_line(line: &str) -> bool {
    let lower = line.to_ascii_lowercase();
    lower.starts_with("stack backtrace")
        || lower.starts_with("backtrace")
        || lower.starts_with("caused by")
        || lower.starts_with("at ")
        || line
            .split_once(':')
            .is_some_and(|(n, _)| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
}

/// An absolute or relative file path (`/home/x/.cargo/...`, `src/a.rs:3:4`, `C:\x`); the
/// service's own routes (`/v1/...`) are not paths.
fn looks_like_path(word: &str) -> bool {
    let w = word.trim_matches(|c: char| "`'\"()[]{},;".contains(c));
    let route = [
        "/v1/",
        "/v2/",
        "/health/",
        "/metrics",
        "/openapi.json",
        "/viewer",
    ]
    .iter()
    .any(|r| w.starts_with(r));
    let absolute = w.starts_with('/') && w[1..].contains('/') && !route;
    let source = w.contains(".rs:") || w.ends_with(".rs");
    let windows = w.len() > 2 && w.as_bytes()[1] == b':' && w.contains('\\');
    absolute || source || windows || w.starts_with("~/")
}

impl std::fmt::Display for AppError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({}): {}", self.code, self.status, self.detail)
    }
}

impl IntoResponse for AppError {
    fn into_response(self) -> Response {
        if self.status.is_server_error() && self.status != StatusCode::SERVICE_UNAVAILABLE {
            tracing::error!(code = self.code, detail = %self.detail, "request failed");
        }
        let body = serde_json::to_vec(&self.problem()).unwrap_or_default();
        let mut res = (self.status, body).into_response();
        let headers = res.headers_mut();
        headers.insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/problem+json"),
        );
        if self.status == StatusCode::SERVICE_UNAVAILABLE {
            headers.insert(header::RETRY_AFTER, HeaderValue::from(RETRY_AFTER_S));
        }
        res
    }
}

impl From<MeshError> for AppError {
    fn from(e: MeshError) -> Self {
        let detail = e.to_string();
        let invalid = |d: String| Self::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_mesh", d);
        match e {
            MeshError::UnsupportedFormat(_) => Self::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_format",
                detail,
            ),
            MeshError::LimitExceeded { what, .. } if what.contains("bytes") => {
                Self::payload_too_large(detail)
            }
            MeshError::LimitExceeded { .. } => Self::mesh_too_large(detail),
            MeshError::Parse { .. }
            | MeshError::Truncated { .. }
            | MeshError::CountMismatch { .. }
            | MeshError::Empty
            | MeshError::NoFaces { .. }
            | MeshError::NonFinite { .. }
            | MeshError::IndexOutOfRange { .. }
            | MeshError::Gltf(_)
            | MeshError::ExternalUri { .. }
            | MeshError::OutOfBounds { .. }
            | MeshError::ZeroArea { .. } => invalid(detail),
            // The service reads from memory only; an i/o error is ours, not the client's.
            MeshError::Io(_) => Self::internal(detail),
        }
    }
}

impl From<SpectralError> for AppError {
    fn from(e: SpectralError) -> Self {
        let detail = e.to_string();
        match e {
            SpectralError::Cancelled => Self::cancelled(detail),
            // A singular or non-converging operator comes from the mesh (disconnected slivers,
            // near-duplicate vertices), so it is reported as unprocessable input.
            SpectralError::Factorization(_) | SpectralError::NotConverged { .. } => Self::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "numerical_failure",
                detail,
            ),
            SpectralError::TooFewVertices { .. } | SpectralError::InvalidInput(_) => {
                Self::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_mesh", detail)
            }
        }
    }
}

impl From<PrepareError> for AppError {
    fn from(e: PrepareError) -> Self {
        match e {
            PrepareError::Mesh(m) => m.into(),
            PrepareError::Spectral(s) => s.into(),
            e @ PrepareError::MainPartTooSmall { .. } => Self::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid_mesh",
                e.to_string(),
            ),
        }
    }
}

impl From<MatchError> for AppError {
    fn from(e: MatchError) -> Self {
        let detail = e.to_string();
        match e {
            MatchError::Cancelled => Self::cancelled(detail),
            MatchError::InvalidInput(_) => {
                Self::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_input", detail)
            }
            MatchError::Numerical { .. } => Self::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "numerical_failure",
                detail,
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mesh_errors_are_client_errors_except_io() {
        let cases = [
            (
                MeshError::UnsupportedFormat("x".into()),
                "unsupported_format",
            ),
            (MeshError::Empty, "invalid_mesh"),
            (
                MeshError::LimitExceeded {
                    what: "vertices",
                    value: 10,
                    limit: 1,
                },
                "mesh_too_large",
            ),
            (
                MeshError::LimitExceeded {
                    what: "input bytes",
                    value: 10,
                    limit: 1,
                },
                "payload_too_large",
            ),
        ];
        for (e, code) in cases {
            let a = AppError::from(e);
            assert_eq!(a.code, code);
            assert!(a.status.is_client_error());
        }
        assert_eq!(AppError::from(MeshError::Io("x".into())).code, "internal");
    }

    /// The `debug_assert` in `AppError::new` does not run in release tests; this covers every
    /// constructor and mapping here, so a new code must be added to `CODES` (and so to the
    /// OpenAPI `Problem` schema).
    #[test]
    fn every_code_is_documented() {
        let mut errors = vec![
            AppError::bad_request(""),
            AppError::not_found(""),
            AppError::overloaded(""),
            AppError::backend_unavailable(""),
            AppError::payload_too_large(""),
            AppError::mesh_too_large(""),
            AppError::unsupported_media_type(""),
            AppError::deadline_exceeded(""),
            AppError::cancelled(""),
            AppError::internal(""),
            MeshError::UnsupportedFormat("x".into()).into(),
            MeshError::Empty.into(),
            SpectralError::Factorization("x".into()).into(),
            SpectralError::InvalidInput("x".into()).into(),
            MatchError::InvalidInput("x".into()).into(),
            MatchError::Numerical {
                stage: "x",
                message: "x".into(),
            }
            .into(),
        ];
        errors.push(AppError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "idempotency_key_reused",
            "",
        ));
        errors.push(AppError::new(
            StatusCode::METHOD_NOT_ALLOWED,
            "method_not_allowed",
            "",
        ));
        errors.push(AppError::new(StatusCode::UNAUTHORIZED, "unauthorized", ""));
        errors.push(AppError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "rate_limited",
            "",
        ));
        errors.push(crate::server::mesh_quota::quota_exceeded(""));
        errors.push(AppError::new(
            StatusCode::REQUEST_TIMEOUT,
            "request_timeout",
            "",
        ));
        for e in &errors {
            assert!(CODES.contains(&e.code), "{} is not in CODES", e.code);
        }
        let seen: std::collections::HashSet<_> = errors.iter().map(|e| e.code).collect();
        assert_eq!(
            seen.len(),
            CODES.len(),
            "CODES lists a code nothing produces"
        );
    }

    #[test]
    fn details_drop_backtraces_and_paths_and_are_capped() {
        let raw = "learned pair: shape mismatch in matmul, lhs: [2, 3], rhs: [4, 5]\n   0: \
            candle_core::error::Error::bt\n             at /root/.cargo/registry/src/index/\
            candle-core-0.11.0/src/error.rs:270:23\n   1: std::rt::lang_start";
        let e = AppError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_input", raw);
        assert_eq!(
            e.detail,
            "learned pair: shape mismatch in matmul, lhs: [2, 3], rhs: [4, 5]"
        );
        let e = AppError::internal("cache dir /var/lib/pdcmatch/cache: permission denied");
        assert_eq!(e.detail, "cache dir <path> permission denied");
        let e = AppError::internal("failed at src/server/work.rs:12:5 stack backtrace");
        assert!(!e.detail.contains("work.rs"), "{}", e.detail);
        // Routes and media types are not paths.
        let e = AppError::not_found("poll /v1/jobs/abc; content type application/json");
        assert_eq!(e.detail, "poll /v1/jobs/abc; content type application/json");
        let echoed = AppError::bad_request(format!("unknown field `{}`", "x".repeat(10_000)));
        assert_eq!(echoed.detail.chars().count(), MAX_DETAIL_CHARS + 1);
        assert!(echoed.detail.ends_with('…'));
        // Multi-byte characters are cut on a boundary.
        let wide = AppError::bad_request("é".repeat(MAX_DETAIL_CHARS * 2));
        assert_eq!(wide.detail.chars().count(), MAX_DETAIL_CHARS + 1);
    }

    #[test]
    fn overload_carries_retry_after() {
        let res = AppError::overloaded("full").into_response();
        assert_eq!(res.status(), StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(res.headers()[header::RETRY_AFTER], "1");
        assert_eq!(
            res.headers()[header::CONTENT_TYPE],
            "application/problem+json"
        );
    }
}
