//! Prometheus metrics (base units, `_seconds`, `_total`; never labelled by ids) and JSON logs.

use std::sync::OnceLock;
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderValue, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use metrics_exporter_prometheus::{Matcher as MetricMatcher, PrometheusBuilder, PrometheusHandle};

use super::jobs::JobState;
use super::state::AppState;
use super::state_clock::{self, StateClock};

/// Latency buckets in seconds, from a cached small pair to a large cold one.
const BUCKETS: &[f64] = &[
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0,
];

/// Buckets of the state backend's round trips: loopback Redis answers in tens of
/// microseconds, the timeout is seconds.
const BACKEND_BUCKETS: &[f64] = &[
    0.0001, 0.00025, 0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.025, 0.05, 0.1,
    0.25, 1.0, 2.5,
];

static HANDLE: OnceLock<Option<PrometheusHandle>> = OnceLock::new();

/// The process-wide Prometheus recorder (installed on first use; `None` if another recorder
/// was installed first, in which case `/metrics` renders nothing).
pub fn handle() -> Option<&'static PrometheusHandle> {
    HANDLE
        .get_or_init(|| {
            let builder = PrometheusBuilder::new()
                .set_buckets_for_metric(MetricMatcher::Suffix("_seconds".into()), BUCKETS)
                .ok()?
                .set_buckets_for_metric(
                    MetricMatcher::Full("pdcmatch_backend_request_duration_seconds".into()),
                    BACKEND_BUCKETS,
                )
                .ok()?
                .set_buckets_for_metric(
                    MetricMatcher::Full(state_clock::METRIC.into()),
                    BACKEND_BUCKETS,
                )
                .ok()?;
            let handle = builder.install_recorder().ok()?;
            metrics::describe_counter!(
                "pdcmatch_http_requests_total",
                "HTTP requests by route and status"
            );
            metrics::describe_histogram!(
                "pdcmatch_http_request_duration_seconds",
                metrics::Unit::Seconds,
                "HTTP request latency by route"
            );
            metrics::describe_histogram!(
                "pdcmatch_stage_duration_seconds",
                metrics::Unit::Seconds,
                "Matcher stage durations"
            );
            metrics::describe_histogram!(
                "pdcmatch_prepare_stage_duration_seconds",
                metrics::Unit::Seconds,
                "Shape preparation stage durations (computed or loaded shapes)"
            );
            metrics::describe_histogram!(
                "pdcmatch_backend_request_duration_seconds",
                metrics::Unit::Seconds,
                "Round trips to the shared state backend (Redis) by operation"
            );
            metrics::describe_histogram!(
                state_clock::METRIC,
                metrics::Unit::Seconds,
                "Summed round trips to the shared state backend that one request (by route) or \
                 one queued job's run (path `job run`) waited for"
            );
            metrics::describe_counter!(
                "pdcmatch_backend_errors_total",
                "Failed or timed-out calls of the shared state backend by operation"
            );
            metrics::describe_gauge!(
                "pdcmatch_shared_queue_waiting",
                "Jobs in the shared queue not yet taken by any replica"
            );
            metrics::describe_gauge!(
                "pdcmatch_shared_queue_pending",
                "Jobs taken from the shared queue and not yet acknowledged (running, or held by \
                 a replica that died until reclaimed)"
            );
            metrics::describe_counter!(
                "pdcmatch_jobs_reclaimed_total",
                "Jobs taken over from a replica that stopped renewing its claim"
            );
            metrics::describe_counter!(
                "pdcmatch_jobs_poisoned_total",
                "Jobs failed after --job-max-attempts starts"
            );
            metrics::describe_counter!(
                "pdcmatch_shared_cache_requests_total",
                "Lookups of the shared prepared-shape cache by result (hit, miss, error)"
            );
            metrics::describe_counter!(
                "pdcmatch_shared_cache_rejected_total",
                "Shared cache entries dropped as damaged or of another format"
            );
            Some(handle)
        })
        .as_ref()
}

/// Records every request by matched route and status (route middleware).
pub async fn track(req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |p| p.as_str().to_string());
    let method = req.method().to_string();
    let start = Instant::now();
    let clock = StateClock::default();
    let res = clock.clone().scope(next.run(req)).await;
    clock.record(&route);
    let status = res.status().as_u16().to_string();
    metrics::counter!("pdcmatch_http_requests_total", "route" => route.clone(), "method" => method, "status" => status)
        .increment(1);
    metrics::histogram!("pdcmatch_http_request_duration_seconds", "route" => route)
        .record(start.elapsed().as_secs_f64());
    res
}

/// Sets the gauges read at scrape time.
async fn refresh(state: &AppState) {
    metrics::gauge!("pdcmatch_queue_depth").set(state.pool.queued() as f64);
    metrics::gauge!("pdcmatch_busy_workers").set(state.pool.busy() as f64);
    metrics::gauge!("pdcmatch_workers").set(state.pool.workers() as f64);
    let (bytes, entries) = state.cache.usage();
    metrics::gauge!("pdcmatch_cache_bytes").set(bytes as f64);
    metrics::gauge!("pdcmatch_cache_entries").set(entries as f64);
    // A shared backend may be unreachable; the scrape still answers (without these gauges).
    if let Ok(n) = state.backend.mesh_count().await {
        metrics::gauge!("pdcmatch_meshes").set(n as f64);
    }
    if let Ok(Some(counts)) = state.backend.job_counts().await {
        for s in JobState::ALL {
            metrics::gauge!("pdcmatch_jobs", "state" => s.label())
                .set(counts.get(&s).copied().unwrap_or(0) as f64);
        }
    }
    if let Some(queue) = &state.queue
        && let Ok((waiting, pending)) = queue.stats().await
    {
        metrics::gauge!("pdcmatch_shared_queue_waiting").set(waiting as f64);
        metrics::gauge!("pdcmatch_shared_queue_pending").set(pending as f64);
    }
    metrics::gauge!("pdcmatch_ready").set(if state.is_ready() { 1.0 } else { 0.0 });
    metrics::gauge!(
        "pdcmatch_build_info",
        "version" => env!("CARGO_PKG_VERSION"),
        "method" => state.matcher.name().to_string()
    )
    .set(1.0);
}

/// `GET /metrics` in the Prometheus text format.
#[utoipa::path(get, path = "/metrics", tag = "meta", summary = "Prometheus metrics",
    operation_id = "metrics",
    responses((status = 200, description = "Text exposition format 0.0.4 (gauges such as \
        `pdcmatch_queue_depth` are refreshed at each scrape)",
        content_type = "text/plain; version=0.0.4; charset=utf-8")))]
pub async fn render(State(state): State<AppState>) -> Response {
    refresh(&state).await;
    let body = handle().map(|h| h.render()).unwrap_or_default();
    let mut res = body.into_response();
    res.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"),
    );
    res
}

/// Installs the tracing subscriber: JSON lines (or text) on stderr, `RUST_LOG` filter.
pub fn init_logging(format: &str) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| EnvFilter::new("info,tower_http=info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = if format == "text" {
        builder.try_init()
    } else {
        builder.json().with_current_span(true).try_init()
    };
}
