//! The service's limits through the real server: job deadlines (`deadline_s`, `--max-job-s`),
//! the session step limit (`--max-step-s`), work refused up front (`--max-job-memory`) and
//! the retention sweep (`--retention-s`).

#[path = "common/http.rs"]
mod http;

use std::time::{Duration, Instant};

use http::{fast_job, fields, problem, slow_job, TestServer};
use serde_json::{json, Value};

async fn result(s: &TestServer, id: &str) -> Value {
    s.get_json(&format!("/v1/jobs/{id}/result")).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_past_its_deadline_succeeds_with_its_best_plan_so_far() {
    let s = TestServer::start(|_| {}).await;
    let mut job = slow_job();
    job["deadline_s"] = json!(1.0);
    let id = s.submit(&job).await["id"].as_str().unwrap().to_string();
    let v = s.wait_finished(&id, Duration::from_secs(60)).await;
    assert_eq!(v["state"], "succeeded", "{v}");
    let r = result(&s, &id).await;
    assert_eq!(r["stats"]["stop_reason"], "deadline", "{}", r["stats"]);
    let runtime = r["stats"]["runtime_s"].as_f64().unwrap();
    assert!(
        runtime >= 0.9,
        "stopped at the deadline, not before: {runtime}"
    );
    // Its best so far: the cuts of the partial tree, the metrics of where they lead.
    assert_eq!(r["points"].as_array().unwrap().len(), 100);
    assert!(
        r["metrics"]["cost"].as_f64().unwrap() <= 240.0,
        "{}",
        r["metrics"]
    );
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_caps_every_job_and_a_job_in_time_is_unchanged() {
    let s = TestServer::start(|c| c.limits.max_job = Duration::from_millis(800)).await;
    // No deadline of its own, and one longer than the cap: the cap stops both.
    let a = s.submit(&slow_job()).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let mut long = slow_job();
    long["deadline_s"] = json!(3600);
    let b = s.submit(&long).await["id"].as_str().unwrap().to_string();
    for id in [&a, &b] {
        let v = s.wait_finished(id, Duration::from_secs(60)).await;
        assert_eq!(v["state"], "succeeded", "{v}");
        let r = result(&s, id).await;
        assert_eq!(r["stats"]["stop_reason"], "deadline");
        assert!(r["stats"]["runtime_s"].as_f64().unwrap() < 10.0);
    }
    s.stop().await;

    // A job that finishes in time gives the plan it gives without a deadline.
    let s = TestServer::start(|_| {}).await;
    let plain = s.submit(&fast_job()).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let mut timed = fast_job();
    timed["deadline_s"] = json!(600);
    let timed = s.submit(&timed).await["id"].as_str().unwrap().to_string();
    for id in [&plain, &timed] {
        s.wait_finished(id, Duration::from_secs(60)).await;
    }
    let (p, t) = (result(&s, &plain).await, result(&s, &timed).await);
    assert_ne!(p["stats"]["stop_reason"], "deadline");
    assert_eq!(p["cuts"], t["cuts"]);
    assert_eq!(p["stats"]["stop_reason"], t["stats"]["stop_reason"]);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_deadline_is_refused_naming_it() {
    let s = TestServer::start(|_| {}).await;
    for bad in [json!(0), json!(-1), json!(1e12), json!("soon"), json!(null)] {
        let mut job = fast_job();
        job["deadline_s"] = bad.clone();
        let r = s.post("/v1/jobs", &job).await;
        let code = r.status().as_u16();
        if bad.is_null() {
            // null is "no deadline", as for every optional field.
            assert_eq!(code, 202, "{bad}");
            continue;
        }
        let p = problem(r, code).await;
        assert!((400..500).contains(&code), "{bad}: {p}");
        assert!(fields(&p).contains(&"deadline_s".to_string()), "{bad}: {p}");
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_step_past_the_step_limit_answers_with_the_best_cut_so_far() {
    let s = TestServer::start(|c| c.limits.max_step = Duration::from_millis(300)).await;
    // A tree of 5e6 nodes per decision takes minutes; the limit cuts each to 0.3 s.
    let req = json!({"scenario": "square-well", "seed": 2,
        "planner": {"kind": "graph-search", "k_f": 5_000_000, "max_cuts": 3},
        "plant": {"beta": 2.995, "phi": 1.939}});
    let r = s.post("/v1/sessions", &req).await;
    assert_eq!(r.status(), 201);
    let sess: Value = r.json().await.unwrap();
    let id = sess["id"].as_str().unwrap().to_string();
    let mut reasons = vec![sess["reason"].clone()];
    let mut steps = 0;
    while reasons.last().unwrap().is_null() {
        let r = s
            .post(&format!("/v1/sessions/{id}/advance"), &json!({}))
            .await;
        assert_eq!(r.status(), 200);
        let v: Value = r.json().await.unwrap();
        assert!(v["done"] == true || v["next_cut"].is_object(), "{v}");
        reasons.push(v["reason"].clone());
        steps += 1;
        assert!(steps <= 3, "{v}");
    }
    // Each decision either found a cut in time or ended the session saying why.
    let end = reasons.last().unwrap().as_str().unwrap();
    assert!(
        matches!(end, "deadline" | "max_cuts" | "converged"),
        "{reasons:?}"
    );
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn work_over_the_memory_limit_is_refused_before_it_is_queued() {
    let s = TestServer::start(|c| {
        c.limits.max_memory = 256 << 20;
        c.workers = 0;
    })
    .await;
    let mut big = slow_job();
    big["planner"]["debulk"] = json!("none");
    let p = problem(s.post("/v1/jobs", &big).await, 422).await;
    assert_eq!(p["type"], "urn:ablation-planner:problem:work-limit", "{p}");
    assert_eq!(fields(&p), ["planner.k_f"], "{p}");
    let msg = p["errors"][0]["message"].as_str().unwrap();
    assert!(msg.contains("MiB") && msg.contains("256 MiB"), "{msg}");
    // Nothing was queued; a small job still is.
    let list = s.get_json("/v1/jobs").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 0, "{list}");
    s.submit(&fast_job()).await;
    // Sessions are sized at creation too.
    let sess = json!({"scenario": "square-well",
        "planner": {"kind": "graph-search", "k_f": 5_000_000}});
    let p = problem(s.post("/v1/sessions", &sess).await, 422).await;
    assert_eq!(fields(&p), ["planner.k_f"], "{p}");
    s.stop().await;
}

async fn metric(s: &TestServer, line: &str) -> Option<f64> {
    let text = s.get("/metrics").await.text().await.unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(line))
        .and_then(|v| v.trim().parse().ok())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retention_deletes_finished_jobs_and_idle_sessions_then_404() {
    let s = TestServer::start(|c| c.limits.retention = Duration::from_secs(2)).await;
    let id = s.submit(&fast_job()).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    s.wait_finished(&id, Duration::from_secs(60)).await;
    let r = s
        .post(
            "/v1/sessions",
            &json!({"scenario": "square-well", "planner": {"kind": "graph-search", "k_f": 2000}}),
        )
        .await;
    assert_eq!(r.status(), 201);
    let sid = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    // Whether the job is still there now depends on how long the session took to plan (the
    // retention is 2 s): only its deletion is asserted.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let (j, ss) = (
            s.get(&format!("/v1/jobs/{id}")).await.status(),
            s.get(&format!("/v1/sessions/{sid}")).await.status(),
        );
        if j == 404 && ss == 404 {
            break;
        }
        // Deleted by the sweep after the retention (2 s), and forgotten by the status cache.
        assert!(
            Instant::now() < deadline,
            "the job and the session are still there after 60 s: {j} {ss}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    problem(s.get(&format!("/v1/jobs/{id}/result")).await, 404).await;
    let jobs = "ablation_retention_deleted_total{kind=\"job\"}";
    let sessions = "ablation_retention_deleted_total{kind=\"session\"}";
    assert_eq!(metric(&s, jobs).await, Some(1.0));
    assert_eq!(metric(&s, sessions).await, Some(1.0));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retention_never_deletes_queued_or_running_jobs() {
    let s = TestServer::start(|c| {
        c.limits.retention = Duration::from_millis(200);
        c.workers = 1;
    })
    .await;
    let running = s.submit(&slow_job()).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let queued = s.submit(&fast_job()).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    s.wait_job(&running, Duration::from_secs(30), |v| {
        v["state"] == "running"
    })
    .await;
    // Several sweeps go by.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert_eq!(
        s.get_json(&format!("/v1/jobs/{running}")).await["state"],
        "running"
    );
    assert_eq!(
        s.get_json(&format!("/v1/jobs/{queued}")).await["state"],
        "queued"
    );
    let jobs = "ablation_retention_deleted_total{kind=\"job\"}";
    assert_eq!(metric(&s, jobs).await, Some(0.0));
    assert_eq!(s.delete(&format!("/v1/jobs/{running}")).await.status(), 202);
    s.stop().await;
}
