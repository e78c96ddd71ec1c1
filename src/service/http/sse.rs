//! `GET /v1/jobs/{id}/events`: a job's life as server-sent events. `state` events on every
//! change of state (the first one at once), `progress` events while it runs; the stream
//! ends after the final `state`. Live snapshots come from the application's watch channel
//! when a worker here runs the job; the store is polled every two seconds for the rest
//! (another instance's run, a restart).

use std::convert::Infallible;
use std::time::Duration;

use axum::extract::{Path, State};
use axum::response::sse::{Event, KeepAlive, Sse};
use futures_util::stream::Stream;
use futures_util::StreamExt;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use super::error::ApiError;
use super::extract::parse_id;
use super::views::JobView;
use super::ApiState;
use crate::service::app::Job;

fn event(kind: &str, n: &mut u64, job: &Job) -> Event {
    *n += 1;
    Event::default()
        .event(kind)
        .id(n.to_string())
        .json_data(JobView::from(job))
        .unwrap_or_else(|_| Event::default().comment("encoding failed"))
}

/// The handler of `GET /v1/jobs/{id}/events`.
pub async fn events(
    State(s): State<ApiState>,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    let id = parse_id(&id, "job")?;
    let (mut rx, now) = s.app.jobs.watch(id).await?;
    let (tx, out) = mpsc::channel::<Event>(32);
    let shutdown = s.shutdown.clone();
    tokio::spawn(async move {
        let mut n = 0u64;
        let jobs = s.app.jobs.clone();
        let mut last = now;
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
            let next: Option<Job> = tokio::select! {
                _ = shutdown.cancelled() => break,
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
