//! Plan jobs over HTTP through a real listener: lifecycle, cancel, queue limits,
//! idempotency, listing, server-sent events, status latency under load, failures.

#[path = "common/http.rs"]
mod http;

use std::time::{Duration, Instant};

use futures_util::StreamExt;
use http::{fast_job, problem, slow_job, TestServer};
use serde_json::{json, Value};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_job_lifecycle_submit_poll_result_list() {
    let s = TestServer::start(|_| {}).await;
    let job = s.submit(&fast_job()).await;
    let id = job["id"].as_str().unwrap().to_string();
    assert!(
        matches!(job["state"].as_str(), Some("queued" | "running")),
        "{job}"
    );
    assert!(job["started_at"].is_null() || job["state"] == "running");
    assert_eq!(job["links"]["result"], format!("/v1/jobs/{id}/result"));

    let done = s.wait_finished(&id, Duration::from_secs(60)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    assert!(done.get("error").is_none());
    let (c, st, f) = (
        &done["created_at"],
        &done["started_at"],
        &done["finished_at"],
    );
    assert!(
        c.as_str().unwrap() <= st.as_str().unwrap() && st.as_str().unwrap() <= f.as_str().unwrap()
    );
    let p = &done["progress"];
    let rounds = p["round"].as_u64().unwrap();
    assert!((1..=3).contains(&rounds), "max_rounds is 3: {p}");
    assert!(p["nodes_expanded"].as_u64().unwrap() > 0);
    assert!(
        p["best_cost"].as_f64().unwrap() < 240.0,
        "C* falls from the flat start: {p}"
    );
    assert!(p["elapsed_s"].as_f64().unwrap() > 0.0);

    let r = s.get_json(&format!("/v1/jobs/{id}/result")).await;
    let cuts = r["cuts"].as_array().unwrap();
    assert!(!cuts.is_empty());
    assert_eq!(cuts.len() as u64, p["cuts"].as_u64().unwrap());
    assert_eq!(r["points"].as_array().unwrap().len(), 100);
    assert_eq!(r["stats"]["rounds"], rounds);
    assert!(matches!(
        r["stats"]["stop_reason"].as_str(),
        Some("max_rounds" | "converged" | "max_cuts")
    ));
    assert!(
        r["metrics"]["mse"].as_f64().unwrap() < 2.4,
        "better than the flat start"
    );

    let list = s.get_json("/v1/jobs").await;
    assert_eq!(list["items"][0]["id"], id.as_str());
    let list = s.get_json("/v1/jobs?state=succeeded").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 1);
    let list = s.get_json("/v1/jobs?state=queued").await;
    assert!(list["items"].as_array().unwrap().is_empty());
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_job_and_seed_give_the_same_plan() {
    let s = TestServer::start(|c| c.workers = 2).await;
    let mut job = fast_job();
    job["seed"] = json!(7);
    let a = s.submit(&job).await;
    let b = s.submit(&job).await;
    let mut results = Vec::new();
    for j in [&a, &b] {
        let id = j["id"].as_str().unwrap();
        assert_eq!(
            s.wait_finished(id, Duration::from_secs(60)).await["state"],
            "succeeded"
        );
        results.push(s.get_json(&format!("/v1/jobs/{id}/result")).await);
    }
    assert_eq!(results[0]["cuts"], results[1]["cuts"]);
    assert_eq!(results[0]["points"], results[1]["points"]);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn result_is_409_until_the_job_has_finished() {
    // No workers: jobs stay queued.
    let s = TestServer::start(|c| c.workers = 0).await;
    let job = s.submit(&fast_job()).await;
    let id = job["id"].as_str().unwrap();
    let p = problem(s.get(&format!("/v1/jobs/{id}/result")).await, 409).await;
    assert!(p["detail"].as_str().unwrap().contains("queued"), "{p}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelling_a_queued_job_is_immediate_and_leaves_the_empty_plan() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let job = s.submit(&fast_job()).await;
    let id = job["id"].as_str().unwrap();
    let r = s.delete(&format!("/v1/jobs/{id}")).await;
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["state"], "cancelled");
    assert!(v["finished_at"].is_string());
    assert_eq!(v["cancel_requested"], true);
    let res = s.get_json(&format!("/v1/jobs/{id}/result")).await;
    assert_eq!(res["cuts"].as_array().unwrap().len(), 0);
    assert_eq!(res["stats"]["stop_reason"], "cancelled");
    assert_eq!(
        res["metrics"]["cost"], 240.0,
        "the flat start of the square well"
    );
    // Again: still cancelled. Unknown: 404.
    assert_eq!(s.delete(&format!("/v1/jobs/{id}")).await.status(), 200);
    problem(
        s.delete("/v1/jobs/8d4ad3f4-33a0-4a66-9e0b-38b8d3a0f0a1")
            .await,
        404,
    )
    .await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelling_a_running_job_stops_it_keeping_the_best_plan() {
    let s = TestServer::start(|c| c.workers = 1).await;
    let job = s.submit(&slow_job()).await;
    let id = job["id"].as_str().unwrap();
    s.wait_job(id, Duration::from_secs(30), |v| {
        v["state"] == "running" && v["progress"]["nodes_expanded"].as_u64().unwrap_or(0) > 0
    })
    .await;
    let r = s.delete(&format!("/v1/jobs/{id}")).await;
    assert_eq!(r.status(), 202, "running: cancellation asked");
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["cancel_requested"], true);
    // The slow job runs for minutes: finishing within this wait means the cancel stopped it.
    let done = s.wait_finished(id, Duration::from_secs(60)).await;
    assert_eq!(done["state"], "cancelled");
    let res = s.get_json(&format!("/v1/jobs/{id}/result")).await;
    assert_eq!(res["stats"]["stop_reason"], "cancelled");
    assert!(res["stats"]["nodes_expanded"].as_u64().unwrap() > 0);
    assert!(res["metrics"]["cost"].as_f64().unwrap() <= 240.0);
    // A finished job cannot be cancelled once more than it is.
    assert_eq!(s.delete(&format!("/v1/jobs/{id}")).await.status(), 200);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelling_a_succeeded_job_is_409() {
    let s = TestServer::start(|_| {}).await;
    let id = s.submit(&fast_job()).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(
        s.wait_finished(&id, Duration::from_secs(60)).await["state"],
        "succeeded"
    );
    problem(s.delete(&format!("/v1/jobs/{id}")).await, 409).await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_answers_429_with_retry_after() {
    let s = TestServer::start(|c| {
        c.workers = 0;
        c.queue_capacity = 2;
    })
    .await;
    let a = s.submit(&fast_job()).await;
    s.submit(&fast_job()).await;
    let r = s.post("/v1/jobs", &fast_job()).await;
    let retry = r
        .headers()
        .get("retry-after")
        .map(|v| v.to_str().unwrap().to_string());
    let p = problem(r, 429).await;
    assert!(retry.unwrap().parse::<u64>().unwrap() >= 1);
    assert!(p["type"].as_str().unwrap().contains("queue-full"), "{p}");
    // Room again once one leaves the queue.
    s.delete(&format!("/v1/jobs/{}", a["id"].as_str().unwrap()))
        .await;
    s.submit(&fast_job()).await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idempotency_key_same_body_same_job_other_body_422() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let send = |key: &'static str, body: String| {
        s.client
            .post(s.url("/v1/jobs"))
            .header("content-type", "application/json")
            .header("idempotency-key", key)
            .body(body)
            .send()
    };
    let body = r#"{"scenario": "square-well", "planner": {"kind": "graph-search", "k_f": 2000}}"#;
    let r1 = send("key-1", body.into()).await.unwrap();
    assert_eq!(r1.status(), 202);
    let j1: Value = r1.json().await.unwrap();
    // Same body with other whitespace and key order: the same job.
    let same = r#"{"planner":{"k_f":2000,"kind":"graph-search"},"scenario":"square-well"}"#;
    let r2 = send("key-1", same.into()).await.unwrap();
    assert_eq!(r2.status(), 202);
    assert_eq!(r2.headers()["idempotent-replayed"], "true");
    let j2: Value = r2.json().await.unwrap();
    assert_eq!(j1["id"], j2["id"]);
    // Same key, another body.
    let other = r#"{"scenario": "sawtooth", "planner": {"kind": "graph-search", "k_f": 2000}}"#;
    let p = problem(send("key-1", other.into()).await.unwrap(), 422).await;
    assert!(p["type"].as_str().unwrap().contains("idempotency"), "{p}");
    // Another key: another job; no key: a new job each time.
    let j3: Value = send("key-2", body.into())
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_ne!(j3["id"], j1["id"]);
    let a = s.submit(&fast_job()).await;
    let b = s.submit(&fast_job()).await;
    assert_ne!(a["id"], b["id"]);
    assert_eq!(
        s.get_json("/v1/jobs").await["items"]
            .as_array()
            .unwrap()
            .len(),
        4
    );
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn listing_pages_with_a_cursor_and_filters_by_state() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let mut ids = Vec::new();
    for _ in 0..5 {
        ids.push(
            s.submit(&fast_job()).await["id"]
                .as_str()
                .unwrap()
                .to_string(),
        );
    }
    s.delete(&format!("/v1/jobs/{}", ids[0])).await;
    let mut seen = Vec::new();
    let mut cursor: Option<String> = None;
    loop {
        let q = match &cursor {
            Some(c) => format!("/v1/jobs?limit=2&cursor={c}"),
            None => "/v1/jobs?limit=2".to_string(),
        };
        let page = s.get_json(&q).await;
        let jobs = page["items"].as_array().unwrap();
        assert!(jobs.len() <= 2);
        seen.extend(jobs.iter().map(|j| j["id"].as_str().unwrap().to_string()));
        match page["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => break,
        }
    }
    let newest_first: Vec<String> = ids.iter().rev().cloned().collect();
    assert_eq!(seen, newest_first);
    let queued = s.get_json("/v1/jobs?state=queued").await;
    assert_eq!(queued["items"].as_array().unwrap().len(), 4);
    let cancelled = s.get_json("/v1/jobs?state=cancelled&limit=10").await;
    assert_eq!(cancelled["items"][0]["id"], ids[0].as_str());
    problem(s.get("/v1/jobs?state=bogus").await, 400).await;
    problem(s.get("/v1/jobs?limit=0").await, 400).await;
    problem(s.get("/v1/jobs?limit=100000").await, 400).await;
    problem(s.get("/v1/jobs?cursor=abc").await, 400).await;
    s.stop().await;
}

/// Reads an SSE stream to its end: (event, data) pairs.
async fn read_events(r: reqwest::Response, timeout: Duration) -> Vec<(String, Value)> {
    assert_eq!(r.status(), 200);
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/event-stream"));
    let mut stream = r.bytes_stream();
    let mut buf = String::new();
    let mut out = Vec::new();
    let deadline = Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let chunk = match tokio::time::timeout(left, stream.next()).await {
            Ok(Some(c)) => c.unwrap(),
            Ok(None) => break,
            Err(_) => panic!("the event stream did not end within {timeout:?}; got {out:?}"),
        };
        buf.push_str(&String::from_utf8_lossy(&chunk));
        while let Some(end) = buf.find("\n\n") {
            let block: String = buf.drain(..end + 2).collect();
            let mut ev = String::from("message");
            let mut data = String::new();
            for line in block.lines() {
                if let Some(v) = line.strip_prefix("event:") {
                    ev = v.trim().to_string();
                } else if let Some(v) = line.strip_prefix("data:") {
                    data.push_str(v.trim_start());
                }
            }
            if !data.is_empty() {
                out.push((ev, serde_json::from_str(&data).unwrap()));
            }
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn server_sent_events_carry_progress_and_end_with_the_final_state() {
    let s = TestServer::start(|c| c.workers = 1).await;
    let job = json!({"scenario": "square-well", "planner": {"kind": "graph-search", "k_f": 100_000, "max_rounds": 4}});
    let id = s.submit(&job).await["id"].as_str().unwrap().to_string();
    let r = s.get(&format!("/v1/jobs/{id}/events")).await;
    let events = read_events(r, Duration::from_secs(120)).await;
    assert!(events.len() >= 2, "{events:?}");
    assert_eq!(events[0].0, "state");
    let (last_kind, last) = events.last().unwrap();
    assert_eq!(last_kind, "state");
    assert_eq!(last["state"], "succeeded");
    assert_eq!(last["id"], id.as_str());
    // Progress only grows.
    let nodes: Vec<u64> = events
        .iter()
        .map(|(_, v)| v["progress"]["nodes_expanded"].as_u64().unwrap())
        .collect();
    assert!(nodes.windows(2).all(|w| w[0] <= w[1]), "{nodes:?}");
    eprintln!(
        "{} events, kinds {:?}",
        events.len(),
        events.iter().map(|e| e.0.as_str()).collect::<Vec<_>>()
    );

    // A finished job: one state event, then the end.
    let again = read_events(
        s.get(&format!("/v1/jobs/{id}/events")).await,
        Duration::from_secs(10),
    )
    .await;
    assert_eq!(again.len(), 1);
    assert_eq!(again[0].1["state"], "succeeded");
    problem(s.get("/v1/jobs/not-a-job/events").await, 404).await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn events_of_a_queued_job_follow_it_to_cancellation() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let id = s.submit(&fast_job()).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let r = s.get(&format!("/v1/jobs/{id}/events")).await;
    let s2 = s.client.clone();
    let url = s.url(&format!("/v1/jobs/{id}"));
    let canceller = tokio::spawn(async move {
        tokio::time::sleep(Duration::from_millis(300)).await;
        s2.delete(url).send().await.unwrap().status()
    });
    let events = read_events(r, Duration::from_secs(20)).await;
    assert_eq!(canceller.await.unwrap(), 200);
    assert_eq!(events.first().unwrap().1["state"], "queued");
    assert_eq!(events.last().unwrap().1["state"], "cancelled");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_calls_answer_while_every_worker_is_busy() {
    let s = TestServer::start(|c| c.workers = 2).await;
    let a = s.submit(&slow_job()).await;
    let b = s.submit(&slow_job()).await;
    let ids = [
        a["id"].as_str().unwrap().to_string(),
        b["id"].as_str().unwrap().to_string(),
    ];
    for id in &ids {
        s.wait_job(id, Duration::from_secs(30), |v| v["state"] == "running")
            .await;
    }
    for i in 0..200 {
        let v = s.get_json(&format!("/v1/jobs/{}", ids[i % 2])).await;
        assert_eq!(v["state"], "running");
    }
    assert_eq!(s.get_json("/readyz").await["workers_busy"], 2);
    for id in &ids {
        s.delete(&format!("/v1/jobs/{id}")).await;
    }
    for id in &ids {
        assert_eq!(
            s.wait_finished(id, Duration::from_secs(10)).await["state"],
            "cancelled"
        );
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_that_cannot_run_is_failed_with_its_error_not_a_crash() {
    use ablation_planner::service::store::{JobQueue, NewJob, SqliteStore};
    let dir = tempfile::tempdir().unwrap();
    // A stored job whose body no longer validates (as after an incompatible upgrade).
    let id = uuid::Uuid::new_v4();
    {
        let store = SqliteStore::open(dir.path()).unwrap();
        let body = json!({"scenario": "no-such-scenario"});
        store
            .submit_job(
                NewJob {
                    id,
                    body,
                    idempotency_key: None,
                    created_at: chrono::Utc::now(),
                    submitted_by: None,
                },
                10,
            )
            .unwrap();
    }
    let s = TestServer::start_in(dir.path(), |_| {}).await;
    let v = s
        .wait_finished(&id.to_string(), Duration::from_secs(20))
        .await;
    assert_eq!(v["state"], "failed");
    assert!(
        v["error"].as_str().unwrap().contains("no-such-scenario"),
        "{v}"
    );
    let p = problem(s.get(&format!("/v1/jobs/{id}/result")).await, 409).await;
    assert!(p["detail"].as_str().unwrap().contains("failed"));
    // The service goes on.
    let ok = s.submit(&fast_job()).await;
    assert_eq!(
        s.wait_finished(ok["id"].as_str().unwrap(), Duration::from_secs(60))
            .await["state"],
        "succeeded"
    );
    s.stop().await;
}
