//! The multi-instance benchmarks, on the PostgreSQL `ABLATION_TEST_DATABASE_URL` names
//! (default `postgres://postgres@127.0.0.1:5432/postgres`); each makes a database of its own.
//!
//! `cargo bench --bench multi_instance -- wakeup` prints how fast a submission and a cancel
//! cross instances (median of 5); `cargo bench --bench multi_instance -- scale-out` runs 3
//! instances x 1 worker, 200 jobs, one killed mid-run; with no name, both.

#[path = "../tests/common/cluster.rs"]
mod cluster;
#[path = "../tests/common/http.rs"]
mod http;
#[path = "../tests/common/pg.rs"]
mod pg;

use std::time::{Duration, Instant};

use cluster::{instance, kill_run, single_instance_plans};
use http::slow_job;
use serde_json::Value;

fn main() {
    if std::env::var_os("ABLATION_TEST_DATABASE_URL").is_none() {
        std::env::set_var(
            "ABLATION_TEST_DATABASE_URL",
            "postgres://postgres@127.0.0.1:5432/postgres",
        );
    }
    let names: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let wants = |n: &str| names.is_empty() || names.iter().any(|a| a == n);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(4)
        .enable_all()
        .build()
        .expect("a tokio runtime");
    let mut failed = false;
    if wants("wakeup") {
        failed |= !rt.block_on(wakeup());
    }
    if wants("scale-out") {
        failed |= !rt.block_on(scale_out());
    }
    if failed {
        std::process::exit(1);
    }
}

/// 3 instances x 1 worker, 200 jobs, one killed mid-run (the default lease, 30 s). False
/// when a job was lost or ran twice, or its plan differs from one instance's.
async fn scale_out() -> bool {
    let Some(db) = pg::test_db("scale_out_benchmark") else {
        eprintln!("scale-out: no PostgreSQL");
        return false;
    };
    let reference = single_instance_plans().await;
    let r = kill_run(&db, 3, 200, "30", &reference).await;
    println!(
        "scale-out: 3 instances x 1 worker, {} jobs, one instance killed mid-run: {} succeeded, \
         {} finished once, {} finished twice, {} run again, longest stuck {:.1} s after the kill (lease 30 s), \
         {:.1} s in all",
        r.jobs,
        r.succeeded,
        r.finished_once,
        r.finished_twice,
        r.rerun,
        r.longest_stuck.as_secs_f64(),
        r.took.as_secs_f64()
    );
    (r.succeeded, r.finished_once, r.finished_twice) == (r.jobs, r.jobs, 0)
}

/// A store time of the job view.
fn at(v: &Value, field: &str) -> chrono::DateTime<chrono::Utc> {
    v[field]
        .as_str()
        .and_then(|t| chrono::DateTime::parse_from_rfc3339(t).ok())
        .unwrap_or_else(|| panic!("no {field} in {v}"))
        .with_timezone(&chrono::Utc)
}

fn median_ms(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Wake-ups across instances, 5 rounds on an idle pair: `a` has one worker, `b` none.
/// Start: a job submitted to `b` until `a`'s worker claims it (`started_at - created_at`,
/// both store times). Cancel: `DELETE` on `b` until `a` records the cancelled run
/// (`finished_at`), and until a status read on `b` shows it.
async fn wakeup() -> bool {
    let Some(db) = pg::test_db("wakeup_benchmark") else {
        eprintln!("wakeup: no PostgreSQL");
        return false;
    };
    let a = instance(&db.url, 1).await;
    let b = instance(&db.url, 0).await;
    let (mut start, mut stop, mut seen) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..5 {
        // Idle: the worker is asleep on its doorbell, between safety-net polls.
        tokio::time::sleep(Duration::from_millis(800)).await;
        let job = b.submit(&slow_job()).await;
        let id = job["id"].as_str().unwrap().to_string();
        let running = b
            .wait_job(&id, Duration::from_secs(30), |v| {
                v["state"] == "running" && v["progress"]["nodes_expanded"].as_u64() > Some(0)
            })
            .await;
        start.push(
            (at(&running, "started_at") - at(&running, "created_at")).num_milliseconds() as f64,
        );
        let (sent, t) = (chrono::Utc::now(), Instant::now());
        let r = b.delete(&format!("/v1/jobs/{id}")).await;
        assert_eq!(r.status(), 202);
        let done = b.wait_finished(&id, Duration::from_secs(30)).await;
        seen.push(t.elapsed().as_secs_f64() * 1e3);
        assert_eq!(done["state"], "cancelled", "{done}");
        stop.push((at(&done, "finished_at") - sent).num_milliseconds() as f64);
    }
    println!("| wake-up (median of 5, ms) | |");
    println!("|---|---|");
    println!(
        "| submitted on an API-only instance -> started on an idle worker instance | {:.0} |",
        median_ms(start.clone())
    );
    println!(
        "| cancel on the API-only instance -> the run stopped on the worker instance | {:.0} |",
        median_ms(stop.clone())
    );
    println!(
        "| cancel on the API-only instance -> its status read shows `cancelled` | {:.0} |",
        median_ms(seen.clone())
    );
    println!("rounds: start {start:?}, stopped {stop:?}, seen {seen:?}");
    b.stop().await;
    a.stop().await;
    true
}
