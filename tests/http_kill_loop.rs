//! The kill -9 loop: the real binary on one data directory, small jobs submitted,
//! SIGKILL at varying moments (jobs queued and mid-run), started again on the same
//! directory, several cycles; at the end every job that was accepted (202) has succeeded.
//! A short lease lets a restart take back the run the kill interrupted within a second.

#[path = "common/http.rs"]
mod http;

use std::time::{Duration, Instant};

use http::Binary;
use serde_json::{json, Value};

const CYCLES: u64 = 5;
const JOBS_PER_CYCLE: u64 = 3;

/// A job of a few hundred ms, different each time (its seed).
fn job(n: u64) -> Value {
    json!({"scenario": "square-well", "seed": n,
        "planner": {"kind": "graph-search", "k_f": 8000, "max_rounds": 2}})
}

fn start(dir: &std::path::Path) -> Binary {
    Binary::start(dir, &["--workers", "1", "--lease-s", "1"])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_accepted_job_succeeds_across_kill_9_cycles() {
    let dir = tempfile::tempdir().unwrap();
    let client = reqwest::Client::new();
    let mut accepted: Vec<String> = Vec::new();
    let mut killed_running = 0;
    for cycle in 0..CYCLES {
        let b = start(dir.path());
        for k in 0..JOBS_PER_CYCLE {
            let r = client
                .post(b.url("/v1/jobs"))
                .json(&job(cycle * JOBS_PER_CYCLE + k))
                .send()
                .await
                .unwrap();
            if r.status() == 202 {
                let v: Value = r.json().await.unwrap();
                accepted.push(v["id"].as_str().unwrap().to_string());
            } else {
                assert!(r.status().is_client_error(), "{}", r.status());
            }
        }
        // Kill at a different moment each cycle: at once, or 0.1 to 0.9 s into the runs.
        tokio::time::sleep(Duration::from_millis(100 * ((cycle * 7) % 10))).await;
        let running: Value = client
            .get(b.url("/v1/jobs?state=running"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        killed_running += running["items"].as_array().map_or(0, Vec::len);
        b.kill9();
    }
    // The last start runs what is left to the end.
    let b = start(dir.path());
    for id in &accepted {
        let deadline = Instant::now() + Duration::from_secs(90);
        loop {
            let v: Value = client
                .get(b.url(&format!("/v1/jobs/{id}")))
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            match v["state"].as_str() {
                Some("succeeded") => break,
                Some("queued" | "running") => {}
                other => panic!("job {id} ended {other:?}: {v}"),
            }
            assert!(Instant::now() < deadline, "job {id} did not finish: {v}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    assert_eq!(accepted.len() as u64, CYCLES * JOBS_PER_CYCLE);
    eprintln!(
        "{} jobs accepted over {CYCLES} kill -9 cycles ({killed_running} killed mid-run), \
         all succeeded",
        accepted.len(),
    );
    b.kill9();
}
