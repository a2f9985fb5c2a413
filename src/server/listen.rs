//! The accept loop of `pdcmatch serve`: HTTP/1.1 and HTTP/2 (cleartext, prior knowledge) on one
//! port, with the bounds a public listener needs and `axum::serve` does not set.
//!
//! - **Header timeout**: a client that has started a request must finish its head (request line
//!   and headers) within `header_timeout`, or the connection is closed (slowloris).
//! - **Idle timeout**: a keep-alive connection with no request in flight and no bytes moving for
//!   `idle_timeout` is closed.
//! - **Body timeout**: a request's body must arrive within `body_timeout` of the end of its
//!   head, or the request is answered `408 request_timeout` and the connection closed
//!   ([`super::body_timeout`]).
//! - **Connection cap**: past `max_connections` open connections, a new one is answered `503
//!   overloaded` (problem+json, `Retry-After`) and closed at once, so file descriptors and
//!   memory stay bounded.
//!
//! When `stop` resolves the listener closes, every connection finishes the request it is
//! serving (HTTP/1.1 closes after it, HTTP/2 sends GOAWAY), and `serve` returns once they are
//! closed or `close_grace` has passed.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use axum::Router;
use axum::response::IntoResponse;
use hyper_util::rt::{TokioExecutor, TokioIo};
use hyper_util::server::conn::auto::Builder;
use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;
use tower::ServiceExt;

use super::body_timeout;
use super::error::AppError;

/// Bounds on client connections (`--header-timeout-s`, `--idle-timeout-s`,
/// `--body-timeout-s`, `--max-connections`).
#[derive(Clone, Copy, Debug)]
pub struct ConnLimits {
    /// Time from a request's first byte to the end of its head.
    pub header_timeout: Duration,
    /// Time a connection may sit with no request in flight and no bytes moving.
    pub idle_timeout: Duration,
    /// Time from the end of a request's head to the end of its body.
    pub body_timeout: Duration,
    /// Open connections at once; more are refused with 503.
    pub max_connections: usize,
}

impl Default for ConnLimits {
    /// 5 s for a request head (a real client sends it in one packet), 60 s idle (longer than
    /// common proxies' upstream keep-alive, so the proxy closes first), 60 s for a body (the
    /// 64 MiB body limit at about 1 MB/s), 1024 connections.
    fn default() -> Self {
        Self {
            header_timeout: Duration::from_secs(5),
            idle_timeout: Duration::from_secs(60),
            body_timeout: Duration::from_secs(60),
            max_connections: 1024,
        }
    }
}

/// Serves `app` on `listener` until `stop` resolves, then closes gracefully (module docs).
pub async fn serve(
    listener: TcpListener,
    app: Router,
    limits: ConnLimits,
    stop: impl Future<Output = ()>,
    close_grace: Duration,
) {
    let slots = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let mut stop = std::pin::pin!(stop);
    loop {
        let (stream, _peer) = tokio::select! {
            _ = &mut stop => break,
            r = listener.accept() => match r {
                Ok(s) => s,
                Err(e) => {
                    // EMFILE and friends: back off instead of spinning.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
        };
        let _ = stream.set_nodelay(true);
        let Ok(permit) = slots.clone().try_acquire_owned() else {
            metrics::counter!("pdcmatch_rejected_connections_total", "reason" => "max_connections")
                .increment(1);
            tokio::spawn(refuse(stream));
            continue;
        };
        let activity = Arc::new(Activity::new());
        let io = TokioIo::new(Tracked {
            inner: stream,
            activity: activity.clone(),
        });
        let (router, act) = (app.clone(), activity.clone());
        let service =
            hyper::service::service_fn(move |req: hyper::Request<hyper::body::Incoming>| {
                let guard = InFlight::enter(act.clone());
                let router = router.clone();
                let version = req.version();
                let (req, expired) = body_timeout::wrap(req, limits.body_timeout);
                async move {
                    let res = router.oneshot(req).await.map(|res| {
                        body_timeout::answer(res, &expired, version, limits.body_timeout)
                    });
                    drop(guard);
                    res
                }
            });
        let conn = Builder::new(TokioExecutor::new())
            .serve_connection_with_upgrades(io, service)
            .into_owned();
        let conn = graceful.watch(conn);
        tokio::spawn(async move {
            let _permit = permit;
            watch_connection(conn, &activity, limits).await;
        });
    }
    drop(listener);
    if tokio::time::timeout(close_grace, graceful.shutdown())
        .await
        .is_err()
    {
        tracing::warn!("connections still open after the close grace period; dropping them");
    }
}

/// Drives one connection, closing it when a request head is too slow or it idles too long.
async fn watch_connection<E>(
    conn: impl Future<Output = Result<(), E>>,
    activity: &Activity,
    limits: ConnLimits,
) where
    E: std::fmt::Display,
{
    let shortest = limits.header_timeout.min(limits.idle_timeout);
    let mut tick = tokio::time::interval(
        (shortest / 4).clamp(Duration::from_millis(20), Duration::from_secs(1)),
    );
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut conn = std::pin::pin!(conn);
    loop {
        tokio::select! {
            r = conn.as_mut() => {
                if let Err(e) = r {
                    tracing::debug!(error = %e, "connection ended with an error");
                }
                return;
            }
            _ = tick.tick() => {
                if let Some(reason) = activity.expired(&limits) {
                    metrics::counter!("pdcmatch_closed_connections_total", "reason" => reason)
                        .increment(1);
                    tracing::debug!(reason, "closing connection");
                    // Dropping the connection closes the socket; nothing is in flight.
                    return;
                }
            }
        }
    }
}

/// Answers a connection over the cap with a 503 and closes it.
async fn refuse(mut stream: TcpStream) {
    let problem = AppError::overloaded("too many open connections; retry later");
    let res = problem.clone().into_response();
    let body = serde_json::to_vec(&problem.problem()).unwrap_or_default();
    let mut head = format!(
        "HTTP/1.1 503 Service Unavailable\r\nconnection: close\r\ncontent-length: {}\r\n",
        body.len()
    );
    for (name, value) in res.headers() {
        if let Ok(v) = value.to_str() {
            head.push_str(&format!("{name}: {v}\r\n"));
        }
    }
    head.push_str("\r\n");
    let write = async {
        stream.write_all(head.as_bytes()).await?;
        stream.write_all(&body).await?;
        stream.shutdown().await
    };
    let _ = tokio::time::timeout(Duration::from_secs(1), write).await;
}

/// What the timeouts look at, shared by a connection's stream, its service and its watcher.
/// Times are milliseconds since `start`.
struct Activity {
    start: Instant,
    /// Last byte read or written.
    last_io: AtomicU64,
    /// When the first byte of a request head arrived with nothing in flight (`u64::MAX`: no
    /// head pending).
    head_since: AtomicU64,
    /// Requests being served on this connection.
    in_flight: AtomicUsize,
}

impl Activity {
    fn new() -> Self {
        Self {
            start: Instant::now(),
            last_io: AtomicU64::new(0),
            head_since: AtomicU64::new(u64::MAX),
            in_flight: AtomicUsize::new(0),
        }
    }

    fn now(&self) -> u64 {
        self.start.elapsed().as_millis() as u64
    }

    fn on_read(&self) {
        let now = self.now();
        self.last_io.store(now, Ordering::Relaxed);
        if self.in_flight.load(Ordering::Acquire) == 0 {
            let _ = self.head_since.compare_exchange(
                u64::MAX,
                now,
                Ordering::AcqRel,
                Ordering::Relaxed,
            );
        }
    }

    fn on_write(&self) {
        self.last_io.store(self.now(), Ordering::Relaxed);
    }

    /// Why the connection should be closed now, if it should.
    fn expired(&self, limits: &ConnLimits) -> Option<&'static str> {
        if self.in_flight.load(Ordering::Acquire) > 0 {
            return None;
        }
        let now = self.now();
        let head = self.head_since.load(Ordering::Acquire);
        if head != u64::MAX {
            (now.saturating_sub(head) > limits.header_timeout.as_millis() as u64)
                .then_some("header_timeout")
        } else {
            let idle = now.saturating_sub(self.last_io.load(Ordering::Relaxed));
            (idle > limits.idle_timeout.as_millis() as u64).then_some("idle_timeout")
        }
    }
}

/// Marks a request in flight for as long as it lives (its head is complete: the header
/// timer stops).
struct InFlight(Arc<Activity>);

impl InFlight {
    fn enter(a: Arc<Activity>) -> Self {
        a.in_flight.fetch_add(1, Ordering::AcqRel);
        a.head_since.store(u64::MAX, Ordering::Release);
        Self(a)
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        // The idle clock starts when the last response is handed to the connection.
        self.0.on_write();
        self.0.in_flight.fetch_sub(1, Ordering::AcqRel);
    }
}

/// A TCP stream that records its reads and writes in [`Activity`].
struct Tracked {
    inner: TcpStream,
    activity: Arc<Activity>,
}

impl AsyncRead for Tracked {
    fn poll_read(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let r = std::pin::Pin::new(&mut self.inner).poll_read(cx, buf);
        if buf.filled().len() > before {
            self.activity.on_read();
        }
        r
    }
}

impl AsyncWrite for Tracked {
    fn poll_write(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &[u8],
    ) -> std::task::Poll<std::io::Result<usize>> {
        let r = std::pin::Pin::new(&mut self.inner).poll_write(cx, buf);
        if matches!(r, std::task::Poll::Ready(Ok(n)) if n > 0) {
            self.activity.on_write();
        }
        r
    }

    fn poll_flush(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}
