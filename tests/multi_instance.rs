//! N instances on one PostgreSQL: live state travels through the database (reads, SSE and
//! cancels on an instance other than the job's), and an instance killed with SIGKILL
//! mid-run loses nothing: another finishes every job once, with the plan a single
//! instance makes for the same seed.
//!
//! Each test makes a database of its own on the server `ABLATION_TEST_DATABASE_URL` names;
//! without it they say they are skipped and pass (under `CI=true` they fail). The timings
//! (wake-ups, the 200-job scale-out) are `cargo bench --bench multi_instance`.

#[path = "common/cluster.rs"]
mod cluster;
#[path = "common/http.rs"]
mod http;
#[path = "common/pg.rs"]
mod pg;

use std::time::Duration;

use cluster::{instance, kill_run, single_instance_plans};
use futures_util::StreamExt;
use http::slow_job;
use serde_json::{json, Value};

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn reads_events_and_cancels_work_on_any_instance() {
    let Some(db) = pg::test_db("reads_events_and_cancels_work_on_any_instance") else {
        return;
    };
    // `a` runs the jobs; `b` has no workers, so whatever it is asked about runs on `a`.
    let a = instance(&db.url, 1).await;
    let b = instance(&db.url, 0).await;
    let ready = b.get_json("/readyz").await;
    assert_eq!(ready["store"], "postgres", "{ready}");

    let job = b.submit(&slow_job()).await;
    let id = job["id"].as_str().unwrap().to_string();
    // Progress written by `a` shows on `b`.
    let running = b
        .wait_job(&id, Duration::from_secs(30), |v| {
            v["state"] == "running" && v["progress"]["nodes_expanded"].as_u64() > Some(0)
        })
        .await;
    assert_eq!(running["attempts"], 1);

    // Events on `b`: the state, then progress that moves.
    let r = b
        .client
        .get(b.url(&format!("/v1/jobs/{id}/events")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let mut stream = r.bytes_stream();
    let mut text = String::new();
    let progressed = tokio::time::timeout(Duration::from_secs(30), async {
        while text.matches("event: progress").count() < 2 {
            match stream.next().await {
                Some(Ok(chunk)) => text.push_str(&String::from_utf8_lossy(&chunk)),
                _ => break,
            }
        }
    })
    .await;
    assert!(
        progressed.is_ok() && text.matches("event: progress").count() >= 2,
        "no progress: {text}"
    );

    // Cancelled through `b`: `a` stops it (how fast is `wakeup_benchmark`'s to say).
    let r = b.delete(&format!("/v1/jobs/{id}")).await;
    assert_eq!(r.status(), 202, "{}", r.text().await.unwrap());
    let done = b.wait_finished(&id, Duration::from_secs(30)).await;
    assert_eq!(done["state"], "cancelled", "{done}");
    // The watch on `b` ends with the final state.
    let _ = tokio::time::timeout(Duration::from_secs(30), async {
        while !text.contains("\"cancelled\"") {
            match stream.next().await {
                Some(Ok(chunk)) => text.push_str(&String::from_utf8_lossy(&chunk)),
                _ => break,
            }
        }
    })
    .await;
    assert!(text.contains("\"cancelled\""), "{text}");
    let best = a.get_json(&format!("/v1/jobs/{id}/result")).await;
    assert_eq!(best["stats"]["stop_reason"], "cancelled");

    // Sessions: made on one instance, stepped on the other, read on the first.
    let mut req = json!({"scenario": "square-well", "planner": {"kind": "graph-search",
        "k_f": 2000, "max_cuts": 2}, "seed": 3, "plant": {"beta": 2.845, "phi": 1.842}});
    req["planner"]["max_cuts"] = json!(2);
    let r = a.post("/v1/sessions", &req).await;
    assert_eq!(r.status(), 201);
    let sess: Value = r.json().await.unwrap();
    let sid = sess["id"].as_str().unwrap();
    let r = b
        .post(&format!("/v1/sessions/{sid}/advance"), &json!({}))
        .await;
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let seen = a.get_json(&format!("/v1/sessions/{sid}")).await;
    assert_eq!(seen["cuts_done"], 1, "{seen}");

    b.stop().await;
    a.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_instance_killed_mid_run_loses_nothing_and_nothing_runs_twice() {
    let Some(db) = pg::test_db("an_instance_killed_mid_run_loses_nothing_and_nothing_runs_twice")
    else {
        return;
    };
    let reference = single_instance_plans().await;
    let r = kill_run(&db, 2, 8, "2", &reference).await;
    println!(
        "kill test: {} jobs, {} succeeded, {} finished once, {} finished twice, {} run again, longest stuck {:.1} s after the kill, {:.1} s in all",
        r.jobs,
        r.succeeded,
        r.finished_once,
        r.finished_twice,
        r.rerun,
        r.longest_stuck.as_secs_f64(),
        r.took.as_secs_f64()
    );
    assert_eq!(r.succeeded, r.jobs);
    assert_eq!((r.finished_once, r.finished_twice), (r.jobs, 0));
    assert!(r.rerun >= 1, "the killed instance's job ran again");
    // How long the killed instance's jobs stood still is a timing: it is printed above and
    // measured by `cargo bench --bench multi_instance -- scale-out`, not asserted here.
}
