//! Nothing accepted is lost: the real binary on a temp data dir, stopped with SIGKILL (no
//! shutdown code runs) or SIGTERM (graceful), started again on the same directory.

#[path = "common/http.rs"]
mod http;

use std::time::{Duration, Instant};

use http::{fast_job, slow_job, Binary};
use serde_json::{json, Value};

async fn get(b: &Binary, path: &str) -> (u16, Value) {
    let r = reqwest::get(b.url(path)).await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

async fn wait_state(b: &Binary, id: &str, want: &[&str], timeout: Duration) -> Value {
    let deadline = Instant::now() + timeout;
    loop {
        let (code, v) = get(b, &format!("/v1/jobs/{id}")).await;
        assert_eq!(code, 200, "{v}");
        if want.contains(&v["state"].as_str().unwrap()) {
            return v;
        }
        assert!(
            Instant::now() < deadline,
            "job {id} not {want:?} after {timeout:?}: {v}"
        );
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_accepted_job_survives_kill_9_and_unfinished_ones_run_again() {
    let dir = tempfile::tempdir().unwrap();

    // 1. A finished job, a queued one (no workers), then SIGKILL.
    let b = Binary::start(dir.path(), &["--workers", "1"]);
    let done_id = b.submit(&fast_job()).await;
    wait_state(&b, &done_id, &["succeeded"], Duration::from_secs(60)).await;
    let (_, before) = get(&b, &format!("/v1/jobs/{done_id}/result")).await;
    b.kill9();

    let b = Binary::start(dir.path(), &["--workers", "0"]);
    let mut queued = fast_job();
    queued["seed"] = json!(1); // the default seed, spelled out: the same plan as done_id
    let queued_id = b.submit(&queued).await;
    b.kill9();

    // 2. A running job, then SIGKILL mid-run.
    let b = Binary::start(dir.path(), &["--workers", "1"]);
    let (_, q) = get(&b, &format!("/v1/jobs/{queued_id}")).await;
    assert!(
        matches!(
            q["state"].as_str(),
            Some("queued" | "running" | "succeeded")
        ),
        "{q}"
    );
    wait_state(&b, &queued_id, &["succeeded"], Duration::from_secs(60)).await;
    let running_id = b
        .submit(&json!({"scenario": "square-well",
        "planner": {"kind": "graph-search", "k_f": 200_000, "max_rounds": 3}, "seed": 5}))
        .await;
    wait_state(&b, &running_id, &["running"], Duration::from_secs(30)).await;
    b.kill9();

    // 3. Everything is there: results kept, the running job runs again and finishes.
    let b = Binary::start(dir.path(), &["--workers", "1"]);
    let (code, after) = get(&b, &format!("/v1/jobs/{done_id}/result")).await;
    assert_eq!(code, 200);
    assert_eq!(after, before, "a finished job keeps its result");
    let (_, again) = get(&b, &format!("/v1/jobs/{queued_id}/result")).await;
    assert_eq!(
        again["cuts"], before["cuts"],
        "the same job and seed give the same plan"
    );
    let rerun = wait_state(&b, &running_id, &["succeeded"], Duration::from_secs(600)).await;
    assert!(rerun["error"].is_null(), "{rerun}");
    let (_, list) = get(&b, "/v1/jobs").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 3);
    b.kill9();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_shuts_down_gracefully_and_requeues_the_running_job() {
    let dir = tempfile::tempdir().unwrap();
    let b = Binary::start(dir.path(), &["--workers", "1"]);
    let id = b.submit(&slow_job()).await;
    wait_state(&b, &id, &["running"], Duration::from_secs(30)).await;
    let status = b.terminate(Duration::from_secs(20));
    assert!(status.success(), "exit status {status:?}");

    // Back on the queue, not cancelled: with no workers it stays queued.
    let b = Binary::start(dir.path(), &["--workers", "0"]);
    let (_, v) = get(&b, &format!("/v1/jobs/{id}")).await;
    assert_eq!(v["state"], "queued", "{v}");
    assert_eq!(v["cancel_requested"], false);
    b.kill9();
}
