//! The job side as one piece: its tasks and planner threads end on the shutdown token, and
//! a run the shutdown interrupts goes back to the queue.

use std::sync::Arc;
use std::time::Duration;

use serde_json::json;

use super::*;
use crate::service::store::SqliteStore;

fn config(workers: usize) -> JobsConfig {
    JobsConfig {
        workers,
        capacity: 16,
        progress_flush: Duration::from_secs(1),
        lease: Duration::from_secs(30),
        planner: crate::service::PlannerPriority::default(),
        limits: Limits::default(),
    }
}

/// A job that plans for minutes unless stopped.
fn slow_job() -> serde_json::Value {
    json!({"scenario": "square-well", "planner": {"kind": "graph-search", "k_f": 5_000_000, "max_rounds": 500}})
}

/// Waits for `job`'s snapshots to say `state` (bounded so that a broken wake-up fails the
/// test instead of hanging it).
async fn wait_for(app: &App, id: uuid::Uuid, state: JobState) -> Job {
    let (mut rx, now) = app.jobs.watch(id).await.unwrap();
    let mut job = now;
    let waited = tokio::time::timeout(Duration::from_secs(120), async {
        while job.state != state {
            match rx.changed().await {
                Ok(()) => job = rx.borrow_and_update().clone(),
                // The live entry ended: the status reads say the rest.
                Err(_) => {
                    job = app.jobs.get(id).await.unwrap();
                    if job.state != state {
                        assert!(!job.state.is_terminal(), "{job:?}");
                        tokio::time::sleep(Duration::from_millis(20)).await;
                    }
                }
            }
        }
    })
    .await;
    drop(rx);
    app.jobs.unwatch(id);
    assert!(waited.is_ok(), "never {state:?}: {job:?}");
    job
}

/// An application on a fresh SQLite store with `workers` planner threads (the directory
/// lives as long as the first value).
async fn started(workers: usize) -> (tempfile::TempDir, Arc<dyn Store>, Shutdown, App) {
    let dir = tempfile::tempdir().unwrap();
    let store: Arc<dyn Store> = Arc::new(SqliteStore::open(dir.path()).unwrap());
    let shutdown = Shutdown::new();
    let app = App::start(
        store.clone(),
        config(workers),
        Arc::new(super::outbound::NoDeliveries),
        shutdown.clone(),
    )
    .await
    .unwrap();
    (dir, store, shutdown, app)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_shutdown_ends_every_task_and_hands_the_running_job_back() {
    let (_dir, store, shutdown, app) = started(1).await;
    let (job, replayed) = app.jobs.submit(slow_job(), None, None).await.unwrap();
    assert!(!replayed);
    let running = wait_for(&app, job.id, JobState::Running).await;
    assert_eq!(running.attempts, 1);

    shutdown.cancel();
    assert!(matches!(app.ready().await, Err(AppError::Unavailable(_))));
    assert!(matches!(
        app.jobs.submit(slow_job(), None, None).await,
        Err(AppError::Unavailable(_))
    ));
    app.join(Duration::from_secs(60)).await;
    // Every task ended (the planner thread's included), none was left behind the timeout.
    assert!(app.tasks.is_empty(), "{} tasks left", app.tasks.len());
    assert_eq!(app.runner.busy(), 0);
    let rec = store.job(job.id).unwrap().unwrap();
    assert_eq!(rec.state, JobState::Queued, "{rec:?}");
    assert_eq!(
        (rec.owner, rec.attempts),
        (None, 0),
        "the interrupted attempt is not counted"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancel_reaches_the_planner_and_the_run_records_its_best_plan() {
    let (_dir, _store, shutdown, app) = started(1).await;
    let (job, _) = app.jobs.submit(slow_job(), None, None).await.unwrap();
    wait_for(&app, job.id, JobState::Running).await;
    let (asked, complete) = app.jobs.cancel(job.id).await.unwrap();
    assert!(asked.cancel_requested && !complete, "{asked:?}");
    let done = wait_for(&app, job.id, JobState::Cancelled).await;
    assert!(done.cancel_requested, "{done:?}");
    let result: serde_json::Value =
        serde_json::from_str(&app.jobs.result(job.id).await.unwrap()).unwrap();
    assert_eq!(result["stats"]["stop_reason"], "cancelled");
    // The finished view is what status reads answer from now on.
    assert_eq!(
        app.jobs.cached(job.id).map(|j| j.state),
        Some(JobState::Cancelled)
    );
    shutdown.cancel();
    app.join(Duration::from_secs(60)).await;
    assert!(app.tasks.is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_workers_jobs_wait_in_the_queue_and_the_tasks_still_end() {
    let (_dir, _store, shutdown, app) = started(0).await;
    let (job, _) = app.jobs.submit(slow_job(), None, None).await.unwrap();
    assert_eq!(job.state, JobState::Queued);
    let (cancelled, complete) = app.jobs.cancel(job.id).await.unwrap();
    assert!(complete);
    assert_eq!(cancelled.state, JobState::Cancelled);
    shutdown.cancel();
    app.join(Duration::from_secs(60)).await;
    assert!(app.tasks.is_empty());
}
