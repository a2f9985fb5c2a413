//! The HTTP service (`pdcmatch serve`): routes, the tower layer stack, and the run loop with
//! graceful shutdown. The matching method is any [`crate::matcher::Matcher`] given to
//! [`AppState::new`]; nothing here depends on which one.

pub mod backend;
pub mod config;
pub mod consumer;
pub mod error;
pub mod handlers;
pub mod input;
pub mod jobrun;
pub mod jobs;
pub mod jobspec;
pub mod meshes;
pub mod openapi;
pub mod pool;
pub mod proto;
pub mod schema;
pub mod state;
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
    let routes = Router::new()
        .route("/v1/match", post(handlers::match_sync))
        .route("/v1/meshes", post(uploads::upload_mesh))
        .route(
            "/v1/meshes/{id}",
            get(uploads::get_mesh).delete(uploads::delete_mesh),
        )
        .route("/v1/meshes/{id}/geometry", get(uploads::get_geometry))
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
    matcher_by_name_with_weights(name, &[])
}

/// The matcher named on the command line, with the weights of a learned method.
pub fn matcher_by_name_with_weights(
    name: &str,
    weights: &[std::path::PathBuf],
) -> anyhow::Result<Arc<dyn Matcher>> {
    use clap::ValueEnum;
    let method = crate::methods::Method::from_str(name, true)
        .map_err(|e| anyhow::anyhow!("unknown --method {name:?}: {e}"))?;
    // threads 0: the kernels use the worker's own rayon pool.
    Ok(Arc::from(crate::methods::matcher_for(
        method,
        weights,
        &crate::methods::MatcherOptions::default(),
    )?))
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

/// Runs the service until SIGTERM/Ctrl-C, then drains: readiness goes false, the listener
/// closes, in-flight requests and queued jobs get `shutdown_grace_s` to finish, after which
/// remaining work is cancelled.
pub async fn serve(args: &ServeArgs) -> anyhow::Result<()> {
    telemetry::init_logging(&args.log_format);
    let config = args.to_config();
    let matcher = matcher_by_name_with_weights(&args.method, &args.weights)?;
    let state = AppState::new(config.clone(), matcher)?;
    let listener = tokio::net::TcpListener::bind(args.bind).await?;
    let addr = listener.local_addr()?;
    // A parseable line for scripts and tests (logs go to stderr).
    println!("pdcmatch listening on http://{addr}");
    tracing::info!(%addr, backend = state.backend.kind(), workers = config.workers, threads_per_worker = config.threads_per_worker,
        queue = config.queue_size, method = %args.method, "listening");
    let st = state.clone();
    tokio::spawn(async move {
        if let Err(e) = st.self_test().await {
            tracing::error!(error = %e, "self-test failed; staying not ready");
        }
    });
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = axum::serve(listener, app(state.clone()))
        .with_graceful_shutdown(async move {
            let _ = stop_rx.await;
        })
        .into_future();
    tokio::pin!(server);
    tokio::select! {
        r = &mut server => return r.map_err(Into::into),
        _ = shutdown_signal() => {}
    }
    tracing::info!("shutdown signal: draining");
    state.begin_drain();
    let _ = stop_tx.send(());
    let grace = Duration::from_secs(args.shutdown_grace_s);
    let until = tokio::time::Instant::now() + grace;
    if tokio::time::timeout_at(until, &mut server).await.is_err() {
        tracing::warn!("connections still open after the grace period");
    }
    // Background jobs have no connection; wait for the pool too.
    while !state.pool.is_idle() && tokio::time::Instant::now() < until {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    if !state.pool.is_idle() {
        tracing::warn!("cancelling work still running after the grace period");
        state.running.cancel_all();
    }
    tracing::info!("drained; exiting");
    Ok(())
}
