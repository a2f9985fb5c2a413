//! The body-read timeout of the listener (`--body-timeout-s`): a request's body must arrive
//! within a bound from the end of its head, or the request is answered `408 request_timeout`
//! and its connection closed. Without it a client that sends its headers and then trickles
//! the body (a byte a second) would hold a connection, an in-flight slot and a handler for as
//! long as it likes: the header timeout stops at the end of the head, and the idle timeout
//! does not apply while a request is in flight.
//!
//! [`TimedBody`] wraps the incoming body; once the bound has passed, its next poll fails (the
//! handler's read ends with an error) and the shared flag tells [`answer`] to replace the
//! handler's response.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::Body;
use axum::http::{HeaderValue, StatusCode, Version, header};
use axum::response::{IntoResponse, Response};
use hyper::body::{Body as HttpBody, Bytes, Frame, SizeHint};

use super::error::AppError;

/// The error a timed-out body yields to its reader.
#[derive(Debug, thiserror::Error)]
#[error("the request body did not arrive within {0:?}")]
pub struct BodyTimeout(Duration);

/// A request body that fails once `limit` has passed since it was wrapped.
pub struct TimedBody<B> {
    inner: B,
    sleep: Pin<Box<tokio::time::Sleep>>,
    limit: Duration,
    expired: Arc<AtomicBool>,
    done: bool,
}

impl<B> TimedBody<B> {
    /// Wraps `inner`; the flag is set when the bound passes before the body's end.
    pub fn new(inner: B, limit: Duration) -> (Self, Arc<AtomicBool>) {
        let expired = Arc::new(AtomicBool::new(false));
        let body = Self {
            inner,
            sleep: Box::pin(tokio::time::sleep(limit)),
            limit,
            expired: expired.clone(),
            done: false,
        };
        (body, expired)
    }
}

impl<B> HttpBody for TimedBody<B>
where
    B: HttpBody<Data = Bytes> + Unpin,
    B::Error: Into<axum::BoxError>,
{
    type Data = Bytes;
    type Error = axum::BoxError;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = &mut *self;
        if this.done {
            return Poll::Ready(None);
        }
        match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(None) => {
                this.done = true;
                Poll::Ready(None)
            }
            Poll::Ready(Some(frame)) => Poll::Ready(Some(frame.map_err(Into::into))),
            Poll::Pending => match this.sleep.as_mut().poll(cx) {
                Poll::Ready(()) => {
                    this.done = true;
                    this.expired.store(true, Ordering::Release);
                    Poll::Ready(Some(Err(Box::new(BodyTimeout(this.limit)))))
                }
                Poll::Pending => Poll::Pending,
            },
        }
    }

    fn is_end_stream(&self) -> bool {
        self.done || self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// The request with its body timed (see [`TimedBody`]) and the flag of its expiry.
pub fn wrap<B>(
    req: axum::http::Request<B>,
    limit: Duration,
) -> (axum::http::Request<Body>, Arc<AtomicBool>)
where
    B: HttpBody<Data = Bytes> + Unpin + Send + 'static,
    B::Error: Into<axum::BoxError>,
{
    let (parts, body) = req.into_parts();
    let (timed, expired) = TimedBody::new(body, limit);
    (
        axum::http::Request::from_parts(parts, Body::new(timed)),
        expired,
    )
}

/// `res`, unless the body timed out: then `408 request_timeout`, closing an HTTP/1 connection
/// (the rest of the body is never read).
pub fn answer(res: Response, expired: &AtomicBool, version: Version, limit: Duration) -> Response {
    if !expired.load(Ordering::Acquire) {
        return res;
    }
    metrics::counter!("pdcmatch_rejected_requests_total", "reason" => "body_timeout").increment(1);
    let mut res = AppError::new(
        StatusCode::REQUEST_TIMEOUT,
        "request_timeout",
        format!(
            "the request body did not arrive within {} s of its headers (--body-timeout-s); \
             send it faster or in smaller requests",
            limit.as_secs_f64()
        ),
    )
    .into_response();
    if version < Version::HTTP_2 {
        res.headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    res
}
