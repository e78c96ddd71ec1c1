//! Reading the rest of a request body the answer did not need ([`drain_unread`]), so that
//! the client reads the answer.
//!
//! A service that answers before the body is in (413 over the body limit, 401 without a
//! key, 429 over the rate) and then closes the connection leaves the client's unsent
//! bytes unread; the kernel answers them with a reset, and a client still writing sees a
//! broken pipe instead of the 413. So the body is wrapped, and when the answer is ready
//! and the body not read to its end, the rest is read and dropped, up to
//! [`DRAIN_MAX_BYTES`] or [`DRAIN_MAX_TIME`]; past either bound the answer says
//! `Connection: close`. A client that asked `Expect: 100-continue` and was never told to
//! go on has sent nothing: nothing is drained.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::task::Poll;
use std::time::Duration;

use axum::body::{Body, BodyDataStream};
use axum::extract::Request;
use axum::http::{header, HeaderValue};
use axum::middleware::Next;
use axum::response::Response;
use futures_util::StreamExt;

use crate::service::lock;

/// Most bytes read and dropped after an answer.
pub const DRAIN_MAX_BYTES: usize = 64 << 20;
/// Longest time spent doing so.
pub const DRAIN_MAX_TIME: Duration = Duration::from_secs(10);

/// The body and what became of it, shared by the wrapper the handlers read and this layer.
struct Shared {
    body: Mutex<Option<BodyDataStream>>,
    /// The stream has ended (everything was read).
    ended: AtomicBool,
    /// Someone polled it (with `Expect: 100-continue`, the client was told to send).
    polled: AtomicBool,
}

fn has_body(req: &Request) -> bool {
    let h = req.headers();
    h.contains_key(header::TRANSFER_ENCODING)
        || h.get(header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.trim() != "0")
}

/// The layer described in the module's comment.
pub async fn drain_unread(req: Request, next: Next) -> Response {
    if !has_body(&req) {
        return next.run(req).await;
    }
    let expects_continue = req
        .headers()
        .get(header::EXPECT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.eq_ignore_ascii_case("100-continue"));
    let (parts, body) = req.into_parts();
    let shared = Arc::new(Shared {
        body: Mutex::new(Some(body.into_data_stream())),
        ended: AtomicBool::new(false),
        polled: AtomicBool::new(false),
    });
    let reader = shared.clone();
    let stream = futures_util::stream::poll_fn(move |cx| {
        reader.polled.store(true, Ordering::Relaxed);
        let mut g = lock(&reader.body);
        let Some(s) = g.as_mut() else {
            return Poll::Ready(None);
        };
        let r = s.poll_next_unpin(cx);
        if let Poll::Ready(None) = r {
            reader.ended.store(true, Ordering::Relaxed);
        }
        r
    });
    let mut resp = next
        .run(Request::from_parts(parts, Body::from_stream(stream)))
        .await;
    if shared.ended.load(Ordering::Relaxed)
        || (expects_continue && !shared.polled.load(Ordering::Relaxed))
    {
        return resp;
    }
    // Taken out: a handler still holding the wrapper reads an ended body from here on.
    let rest = lock(&shared.body).take();
    if let Some(rest) = rest {
        if !drain(rest).await {
            resp.headers_mut()
                .insert(header::CONNECTION, HeaderValue::from_static("close"));
        }
    }
    resp
}

/// Reads `s` to its end within the bounds; whether it got there.
async fn drain(mut s: BodyDataStream) -> bool {
    let read = async {
        let mut n = 0usize;
        while let Some(chunk) = s.next().await {
            match chunk {
                Ok(b) => {
                    n += b.len();
                    if n > DRAIN_MAX_BYTES {
                        return false;
                    }
                }
                Err(_) => return false,
            }
        }
        true
    };
    tokio::time::timeout(DRAIN_MAX_TIME, read)
        .await
        .unwrap_or(false)
}
