//! The HTTP service (`pdcmatch serve`): routes, the tower layer stack, and the run loop with
//! graceful shutdown. The matching method is any [`crate::matcher::Matcher`] given to
//! [`AppState::new`]; nothing here depends on which one.

pub mod auth;
pub mod backend;
pub mod body_timeout;
pub mod config;
pub mod consumer;
pub mod error;
pub mod handlers;
pub mod input;
pub mod jobrun;
pub mod jobs;
pub mod jobspec;
pub mod listen;
pub mod mesh_quota;
pub mod meshes;
pub mod models;
pub mod openapi;
pub mod pool;
pub mod proto;
pub mod ready;
pub mod schema;
pub mod scope;
pub mod state;
pub mod state_clock;
pub mod telemetry;
pub mod time;
pub mod uploads;
pub mod viewer;
pub mod work;

use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::error_handling::HandleErrorLayer;
use axum::extract::DefaultBodyLimit;
use axum::http::{HeaderName, Request};
use axum::response::IntoResponse;
use axum::routing::{get, post};
use tower::ServiceBuilder;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::compression::CompressionLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::{DefaultOnFailure, TraceLayer};

pub use config::{ServeArgs, ServerConfig};
pub use error::AppError;
pub use state::AppState;

use crate::matcher::Matcher;

const REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

/// The router with every route and layer, for `axum::serve` or `tower::ServiceExt::oneshot`.
pub fn app(state: AppState) -> Router {
    let body_limit = state.config.body_limit;
    let max_inflight = state.config.max_inflight;
    let auth = state.auth.clone();
    let routes = Router::new()
        .route("/v1/match", post(handlers::match_sync))
        .route("/v1/meshes", post(uploads::upload_mesh))
        .route(
            "/v1/meshes/{id}",
            get(uploads::get_mesh).delete(uploads::delete_mesh),
        )
        .route("/v1/meshes/{id}/geometry", get(uploads::get_geometry))
        .route("/v1/models", get(handlers::list_models))
        .route("/v1/jobs", post(handlers::create_job))
        .route(
            "/v1/jobs/{id}",
            get(handlers::get_job).delete(handlers::cancel_job),
        )
        .route("/health/live", get(handlers::live))
        .route("/health/ready", get(handlers::ready))
        .route("/v2/health/live", get(handlers::live_v2))
        .route("/v2/health/ready", get(handlers::ready_v2))
        .route("/metrics", get(telemetry::render))
        .route("/openapi.json", get(openapi::openapi))
        .route("/viewer", get(viewer::page))
        .route("/viewer/viewer.js", get(viewer::script))
        .route("/viewer/render.js", get(viewer::renderer))
        .route("/viewer/viewer.css", get(viewer::style))
        .fallback(handlers::fallback)
        .method_not_allowed_fallback(handlers::method_not_allowed)
        // Keys are checked after routing (unknown routes stay 404) and before any handler.
        .route_layer(axum::middleware::from_fn_with_state(
            auth,
            auth::require_key,
        ))
        .route_layer(axum::middleware::from_fn(telemetry::track))
        // axum's own 2 MiB default would refuse real meshes; the configured limit replaces it
        // and its rejections are mapped to `payload_too_large` problems in `input`.
        .layer(DefaultBodyLimit::max(body_limit))
        .with_state(state);
    let _ = telemetry::handle();
    routes.layer(
        ServiceBuilder::new()
            .layer(SetRequestIdLayer::new(REQUEST_ID, MakeRequestUuid))
            .layer(
                TraceLayer::new_for_http().make_span_with(|req: &Request<_>| {
                    let id = req
                        .headers()
                        .get(REQUEST_ID)
                        .and_then(|v| v.to_str().ok())
                        .unwrap_or("-");
                    tracing::info_span!("request", method = %req.method(), uri = %req.uri(), request_id = %id)
                })
                // 503 (overload, not ready) and 4xx are expected outcomes, not errors.
                .on_failure(DefaultOnFailure::new().level(tracing::Level::WARN)),
            )
            .layer(PropagateRequestIdLayer::new(REQUEST_ID))
            .layer(CatchPanicLayer::custom(|_| {
                AppError::internal("the handler panicked").into_response()
            }))
            .layer(axum::middleware::from_fn_with_state(
                body_limit,
                handlers::refuse_oversized,
            ))
            .layer(CompressionLayer::new())
            // Backpressure for everything, including cheap routes: past `max_inflight`
            // concurrent requests, shed with 503 instead of queueing connections.
            .layer(HandleErrorLayer::new(|_: tower::BoxError| async {
                metrics::counter!("pdcmatch_rejected_requests_total", "reason" => "inflight")
                    .increment(1);
                AppError::overloaded("too many requests in flight")
            }))
            .load_shed()
            .concurrency_limit(max_inflight),
    )
}

/// The weight-free matcher named on the command line.
pub fn matcher_by_name(name: &str) -> anyhow::Result<Arc<dyn Matcher>> {
    matcher_by_name_with_weights(name, &[], None)
}

/// The matcher named on the command line, with the weights of a learned method and the bytes
/// its feature cache may hold (`None`: the method's default).
pub fn matcher_by_name_with_weights(
    name: &str,
    weights: &[std::path::PathBuf],
    feature_cache_bytes: Option<u64>,
) -> anyhow::Result<Arc<dyn Matcher>> {
    let method = config::parse_method(name)?;
    // threads 0: the kernels use the worker's own rayon pool.
    let options = crate::methods::MatcherOptions {
        feature_cache_bytes,
        ..Default::default()
    };
    Ok(Arc::from(crate::methods::matcher_for(
        method, weights, &options,
    )?))
}

/// The matchers `serve` runs: with the learned method and no `--weights`, every shipped model
/// and `auto` (default `--model`); otherwise the one matcher named on the command line.
/// `feature_cache_bytes` bounds the network features kept across pairs, shared out evenly
/// between the shipped models.
pub fn served_models(
    args: &ServeArgs,
    feature_cache_bytes: Option<u64>,
) -> anyhow::Result<models::ServedModels> {
    let method = config::parse_method(&args.method)?;
    let choice = match &args.model {
        Some(name) => name
            .parse::<crate::learned::registry::ModelChoice>()
            .map_err(|e| anyhow::anyhow!("--model / PDCMATCH_MODEL: {e}"))?,
        None => Default::default(),
    };
    if method == crate::methods::Method::Learned && args.weights.is_empty() {
        let n_models = crate::learned::registry::MODELS.len() as u64;
        // threads 0: the kernels use the worker's own rayon pool.
        let options = crate::methods::MatcherOptions {
            feature_cache_bytes: feature_cache_bytes.map(|b| b / n_models.max(1)),
            ..Default::default()
        };
        return models::ServedModels::shipped(choice, &options);
    }
    if args.model.is_some() {
        anyhow::bail!(
            "--model picks a shipped model of the learned method; with --weights or \
             --method {} leave it out",
            args.method
        );
    }
    let matcher = matcher_by_name_with_weights(&args.method, &args.weights, feature_cache_bytes)?;
    Ok(models::ServedModels::single(matcher))
}

/// Resolves on SIGTERM or Ctrl-C.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}

/// After the drain, a replica with in-memory state keeps answering for this long (bounded by
/// the drain timeout) so clients polling with `Retry-After: 1` collect the last results before
/// they vanish with the process; with a shared backend they are in Redis and it exits at once.
const RESULT_LINGER: Duration = Duration::from_secs(3);

/// How long open connections get to finish their last response once the listener closes.
const CLOSE_GRACE: Duration = Duration::from_secs(5);

/// Runs the service until SIGTERM/Ctrl-C, then drains as Kubernetes expects: readiness goes
/// false and new work gets `503 overloaded` while health, metrics and job reads are still
/// answered; in-flight requests and accepted jobs get `--drain-timeout-s` to finish (then
/// they are cancelled); the listener closes last.
pub async fn serve(args: &ServeArgs) -> anyhow::Result<()> {
    telemetry::init_logging(&args.log_format);
    let config = args.to_config();
    let state = AppState::with_models(
        config.clone(),
        served_models(args, Some(config.feature_cache_bytes))?,
    )?;
    let listener = tokio::net::TcpListener::bind(args.bind).await?;
    let addr = listener.local_addr()?;
    // A parseable line for scripts and tests (logs go to stderr).
    println!("pdcmatch listening on http://{addr}");
    tracing::info!(%addr, backend = state.backend.kind(), workers = config.workers, threads_per_worker = config.threads_per_worker,
        queue = config.queue_size, method = %args.method, "listening");
    if let Some(auth) = &state.auth {
        auth.spawn_watcher(Duration::from_secs(2));
    }
    let st = state.clone();
    tokio::spawn(async move {
        if let Err(e) = st.self_test().await {
            tracing::error!(error = %e, "self-test failed; staying not ready");
        }
    });
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(listen::serve(
        listener,
        app(state.clone()),
        args.conn_limits(),
        async move {
            let _ = stop_rx.await;
        },
        CLOSE_GRACE,
    ));
    shutdown_signal().await;
    tracing::info!("shutdown signal: draining");
    state.begin_drain();
    let until = tokio::time::Instant::now() + Duration::from_secs(args.drain_timeout_s);
    while !state.is_idle() && tokio::time::Instant::now() < until {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    if !state.is_idle() {
        tracing::warn!("cancelling work still running after the drain timeout");
        state.running.cancel_all();
        // Cancelled jobs record their outcome within a check or two.
        let t = tokio::time::Instant::now() + Duration::from_secs(2);
        while !state.is_idle() && tokio::time::Instant::now() < t {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    } else if !state.backend.shared() {
        tokio::time::sleep_until(until.min(tokio::time::Instant::now() + RESULT_LINGER)).await;
    }
    let _ = stop_tx.send(());
    if let Err(e) = server.await {
        tracing::warn!(error = %e, "the listener task failed");
    }
    tracing::info!("drained; exiting");
    Ok(())
}
