//! Determinism through the service: the same job and seed give the same plan whatever the
//! number of planner threads, `--workers` and rayon's pool (`RAYON_NUM_THREADS`) alike, and
//! whether copies of the job run one after another or side by side on the shared pool.

#[path = "common/http.rs"]
mod http;

use std::time::{Duration, Instant};

use http::Binary;
use serde_json::{json, Value};

async fn get(b: &Binary, path: &str) -> Value {
    let r = reqwest::get(b.url(path)).await.unwrap();
    assert_eq!(r.status(), 200, "{path}");
    r.json().await.unwrap()
}

/// The plan (cuts and final points) of a job, once it has succeeded.
async fn plan(b: &Binary, id: &str) -> (Value, Value) {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let v = get(b, &format!("/v1/jobs/{id}")).await;
        match v["state"].as_str().unwrap() {
            "succeeded" => break,
            "queued" | "running" => {}
            other => panic!("job {id} {other}: {v}"),
        }
        assert!(
            Instant::now() < deadline,
            "job {id} not finished after 120 s: {v}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let r = get(b, &format!("/v1/jobs/{id}/result")).await;
    assert!(!r["cuts"].as_array().unwrap().is_empty(), "{r}");
    (r["cuts"].clone(), r["points"].clone())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn same_job_and_seed_same_plan_for_1_2_and_3_planner_threads() {
    // A small graph search (the planner that spreads over rayon's pool), not the default
    // seed.
    let job = json!({"scenario": "two-cut", "seed": 9,
                     "planner": {"kind": "graph-search", "k_f": 3000, "max_rounds": 2}});
    let mut plans = Vec::new();
    for n in ["1", "2", "3"] {
        let dir = tempfile::tempdir().unwrap();
        let b = Binary::start_env(dir.path(), &["--workers", n], &[("RAYON_NUM_THREADS", n)]);
        // Three copies: with more than one worker they plan side by side.
        let mut ids = Vec::new();
        for _ in 0..3 {
            ids.push(b.submit(&job).await);
        }
        for id in &ids {
            plans.push((n, plan(&b, id).await));
        }
        b.kill9();
    }
    let (_, first) = &plans[0];
    for (n, p) in &plans {
        assert_eq!(
            p, first,
            "the plan with {n} planner threads differs from 1 thread's"
        );
    }
}
