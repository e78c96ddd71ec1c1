//! `/v1/jobs`: submit, status, result, list, cancel, server-sent events.

use std::collections::HashMap;
use std::convert::Infallible;
use std::time::Duration;

use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Json;
use futures_util::stream::Stream;
use futures_util::StreamExt;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use super::{parse_id, timeout, JsonBody, Routes};
use crate::service::config::Config;
use crate::service::error::ApiError;
use crate::service::jobs::JobView;
use crate::service::store::JobState;
use crate::service::AppState;

pub const DEFAULT_LIMIT: usize = 50;
pub const MAX_LIMIT: usize = 500;

pub fn routes(cfg: &Config) -> Routes {
    let t = timeout(cfg.request_timeout);
    Routes::new()
        .add(
            "/v1/jobs",
            &["GET", "POST"],
            get(list).post(submit).layer(t),
        )
        .add(
            "/v1/jobs/{id}",
            &["GET", "DELETE"],
            get(status).delete(cancel).layer(t),
        )
        .add("/v1/jobs/{id}/result", &["GET"], get(result).layer(t))
        .add("/v1/jobs/{id}/events", &["GET"], get(events))
}

fn idempotency_key(h: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(v) = h.get("idempotency-key") else {
        return Ok(None);
    };
    let s = v
        .to_str()
        .ok()
        .map(str::trim)
        .filter(|s| !s.is_empty() && s.len() <= 255)
        .ok_or_else(|| {
            ApiError::malformed("Idempotency-Key must be 1 to 255 visible ASCII characters")
        })?;
    // The structured-field form of the IETF draft quotes the key: accept both.
    Ok(Some(s.trim_matches('"').to_string()))
}

async fn submit(
    State(s): State<AppState>,
    headers: HeaderMap,
    JsonBody(body): JsonBody,
) -> Result<Response, ApiError> {
    let key = idempotency_key(&headers)?;
    let (view, replayed) = s.jobs.submit(body, key).await?;
    let location = HeaderValue::from_str(&view.links.self_).map_err(ApiError::internal)?;
    let mut r = (StatusCode::ACCEPTED, Json(view)).into_response();
    r.headers_mut().insert(header::LOCATION, location);
    if replayed {
        r.headers_mut()
            .insert("idempotent-replayed", HeaderValue::from_static("true"));
    }
    Ok(r)
}

async fn status(
    State(s): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<JobView>, ApiError> {
    let id = parse_id(&id, "job")?;
    Ok(Json(s.jobs.get(id).await?))
}

async fn result(State(s): State<AppState>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = parse_id(&id, "job")?;
    let json = s.jobs.result(id).await?;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        json,
    )
        .into_response())
}

async fn cancel(State(s): State<AppState>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = parse_id(&id, "job")?;
    let (view, complete) = s.jobs.cancel(id).await?;
    let code = if complete {
        StatusCode::OK
    } else {
        StatusCode::ACCEPTED
    };
    Ok((code, Json(view)).into_response())
}

async fn list(
    State(s): State<AppState>,
    Query(q): Query<HashMap<String, String>>,
) -> Result<Json<crate::service::jobs::JobPage>, ApiError> {
    let state = match q.get("state").map(String::as_str) {
        None | Some("") => None,
        Some(v) => Some(JobState::parse(v).ok_or_else(|| {
            ApiError::malformed(format!(
                "state must be one of queued, running, succeeded, failed, cancelled; got {v:?}"
            ))
        })?),
    };
    let limit = match q.get("limit") {
        None => DEFAULT_LIMIT,
        Some(v) => v
            .parse::<usize>()
            .ok()
            .filter(|n| (1..=MAX_LIMIT).contains(n))
            .ok_or_else(|| {
                ApiError::malformed(format!(
                    "limit must be an integer 1..={MAX_LIMIT}, got {v:?}"
                ))
            })?,
    };
    let before = match q.get("cursor").map(String::as_str) {
        None | Some("") => None,
        Some(v) => Some(v.parse::<i64>().ok().filter(|n| *n > 0).ok_or_else(|| {
            ApiError::malformed(format!("cursor {v:?} is not one this service gave out"))
        })?),
    };
    Ok(Json(s.jobs.list(state, limit, before).await?))
}

fn event(kind: &str, n: &mut u64, v: &JobView) -> Event {
    *n += 1;
    Event::default()
        .event(kind)
        .id(n.to_string())
        .json_data(v)
        .unwrap_or_else(|_| Event::default().comment("encoding failed"))
}

/// `GET /v1/jobs/{id}/events`: `state` events on every change of state (the first one at
/// once), `progress` events while it runs, the stream ends after the final `state`.
async fn events(
    State(s): State<AppState>,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    let id = parse_id(&id, "job")?;
    let (mut rx, rec) = s.jobs.watch(id).await?;
    let (tx, out) = mpsc::channel::<Event>(32);
    let mut shutdown = s.shutdown.clone();
    tokio::spawn(async move {
        let mut n = 0u64;
        let jobs = s.jobs.clone();
        let mut last = jobs.view_live(&rec);
        rx.borrow_and_update();
        if tx.send(event("state", &mut n, &last)).await.is_err() || last.state.is_terminal() {
            drop(rx);
            jobs.unwatch(id);
            return;
        }
        let mut poll = tokio::time::interval(Duration::from_secs(2));
        poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        poll.tick().await;
        let mut live = true;
        loop {
            let next: Option<JobView> = tokio::select! {
                _ = shutdown.changed() => break,
                _ = tx.closed() => break,
                r = rx.changed(), if live => match r {
                    Ok(()) => Some(rx.borrow_and_update().clone()),
                    Err(_) => { live = false; None }
                },
                _ = poll.tick() => match jobs.get(id).await {
                    Ok(v) if v.state != last.state => Some(v),
                    Ok(_) => None,
                    Err(_) => break,
                },
            };
            let Some(v) = next else { continue };
            let kind = if v.state != last.state {
                "state"
            } else {
                "progress"
            };
            if v == last {
                continue;
            }
            if tx.send(event(kind, &mut n, &v)).await.is_err() {
                break;
            }
            let end = v.state.is_terminal();
            last = v;
            if end {
                break;
            }
            // Coalesce bursts of progress into at most ten events a second.
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        drop(rx);
        jobs.unwatch(id);
    });
    Ok(Sse::new(ReceiverStream::new(out).map(Ok)).keep_alive(KeepAlive::default()))
}
