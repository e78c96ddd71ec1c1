//! `GET /v1/jobs/{id}` answers from the instance's status cache: what it shows must be what
//! the store says, at once for what this instance did (submit, claim, finish, cancel) and
//! within the sync interval for what another instance on the same PostgreSQL did.

#[path = "common/http.rs"]
mod http;
#[path = "common/pg.rs"]
mod pg;

use std::time::Duration;

use http::{fast_job, slow_job, TestServer};
use serde_json::Value;

fn state(v: &Value) -> &str {
    v["state"].as_str().unwrap_or("")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_finished_job_reads_finished_with_its_result() {
    let s = TestServer::start(|_| {}).await;
    let job = s.submit(&fast_job()).await;
    let id = job["id"].as_str().unwrap();
    // The submission itself is cached: the first read already knows the job.
    let first = s.get_json(&format!("/v1/jobs/{id}")).await;
    assert!(
        matches!(state(&first), "queued" | "running" | "succeeded"),
        "{first}"
    );
    let done = s.wait_finished(id, Duration::from_secs(60)).await;
    assert_eq!(state(&done), "succeeded", "{done}");
    assert!(done["finished_at"].is_string(), "{done}");
    // The finished view is the stored one: its progress is the result's.
    let result = s.get_json(&format!("/v1/jobs/{id}/result")).await;
    assert_eq!(
        done["progress"]["cuts"].as_u64(),
        result["cuts"].as_array().map(|c| c.len() as u64),
        "{done}"
    );
    assert_eq!(
        done["progress"]["nodes_expanded"],
        result["stats"]["nodes_expanded"]
    );
    // And it stays so on every later read.
    for _ in 0..20 {
        assert_eq!(s.get_json(&format!("/v1/jobs/{id}")).await, done);
    }
    // An unknown job is still a 404 (a miss goes to the store and finds nothing).
    let r = s.get("/v1/jobs/00000000-0000-4000-8000-000000000000").await;
    assert_eq!(r.status(), 404);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancel_shows_on_the_next_read() {
    let s = TestServer::start(|c| c.workers = 1).await;
    let running = s.submit(&slow_job()).await;
    let rid = running["id"].as_str().unwrap().to_string();
    s.wait_job(&rid, Duration::from_secs(30), |v| state(v) == "running")
        .await;
    // The one worker is busy: this one waits in the queue.
    let queued = s.submit(&slow_job()).await;
    let qid = queued["id"].as_str().unwrap().to_string();
    assert_eq!(
        state(&s.get_json(&format!("/v1/jobs/{qid}")).await),
        "queued"
    );

    // A queued job is cancelled at once, and the next read says so.
    let r = s.delete(&format!("/v1/jobs/{qid}")).await;
    assert_eq!(r.status(), 200);
    let v = s.get_json(&format!("/v1/jobs/{qid}")).await;
    assert_eq!(state(&v), "cancelled", "{v}");
    assert!(v["finished_at"].is_string(), "{v}");

    // A running one is asked to cancel: the next read shows the request, then the end.
    let r = s.delete(&format!("/v1/jobs/{rid}")).await;
    assert_eq!(r.status(), 202);
    let v = s.get_json(&format!("/v1/jobs/{rid}")).await;
    assert!(
        v["cancel_requested"] == true || state(&v) == "cancelled",
        "{v}"
    );
    let done = s.wait_finished(&rid, Duration::from_secs(30)).await;
    assert_eq!(state(&done), "cancelled", "{done}");
    let best = s.get_json(&format!("/v1/jobs/{rid}/result")).await;
    assert_eq!(best["stats"]["stop_reason"], "cancelled");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_instance_reads_its_jobs_from_the_store() {
    let s = TestServer::start(|_| {}).await;
    let id = s.submit(&fast_job()).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let done = s.wait_finished(&id, Duration::from_secs(60)).await;
    let dir = s.stop().await.unwrap();
    // A fresh process: an empty cache, filled from the store by the first read.
    let s = TestServer::start_in(dir.path(), |_| {}).await;
    assert_eq!(s.get_json(&format!("/v1/jobs/{id}")).await, done);
    assert_eq!(s.get_json(&format!("/v1/jobs/{id}")).await, done);
    s.stop().await;
}

/// An in-process instance on the database `url`.
async fn instance(url: &str, workers: usize) -> TestServer {
    let url = url.to_string();
    TestServer::start(move |c| {
        *c = c.clone().shared(Some(url));
        c.workers = workers;
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn another_instances_claim_finish_and_cancel_show_here() {
    let Some(db) = pg::test_db("another_instances_claim_finish_and_cancel_show_here") else {
        return;
    };
    // `a` has no workers: every job it is asked about runs on `b`.
    let a = instance(&db.url, 0).await;
    let b = instance(&db.url, 1).await;

    // Submitted (and so cached as queued) on `a`; claimed and finished by `b`.
    let id = a.submit(&fast_job()).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let on_b = b.wait_finished(&id, Duration::from_secs(60)).await;
    assert_eq!(state(&on_b), "succeeded", "{on_b}");
    let on_a = a.wait_finished(&id, Duration::from_secs(30)).await;
    assert_eq!(on_a, on_b);

    // Running on `b`, cancelled through `a`: `a` shows the request at once (it made it),
    // and the end that `b` records.
    let id = a.submit(&slow_job()).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let running = a
        .wait_job(&id, Duration::from_secs(30), |v| state(v) == "running")
        .await;
    assert_eq!(running["attempts"], 1, "{running}");
    let r = a.delete(&format!("/v1/jobs/{id}")).await;
    assert_eq!(r.status(), 202, "{}", r.text().await.unwrap());
    let v = a.get_json(&format!("/v1/jobs/{id}")).await;
    assert!(
        v["cancel_requested"] == true || state(&v) == "cancelled",
        "{v}"
    );
    let done = a.wait_finished(&id, Duration::from_secs(10)).await;
    assert_eq!(state(&done), "cancelled", "{done}");
    assert_eq!(
        b.wait_finished(&id, Duration::from_secs(10)).await,
        done,
        "both instances show the same final view"
    );
    b.stop().await;
    a.stop().await;
}
