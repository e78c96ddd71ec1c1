//! N instances on one PostgreSQL: live state travels through the database (reads, SSE and
//! cancels on an instance other than the job's), and an instance killed with SIGKILL
//! mid-run loses nothing: another finishes every job once, with the plan a single
//! instance makes for the same seed.
//!
//! Each test makes a database of its own on the server `ABLATION_TEST_DATABASE_URL` names;
//! without it they say they are skipped and pass. `scale_out_benchmark` (ignored) is the
//! 3-instance, 200-job run of the README's measured table; `wakeup_benchmark` (ignored)
//! prints how fast a submission and a cancel cross instances.

#[path = "common/http.rs"]
mod http;
#[path = "common/pg.rs"]
mod pg;

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use http::{fast_job, slow_job, TestServer};
use reqwest::Client;
use serde_json::{json, Value};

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

/// The real binary on the database `url`, its log (at info) in `log`.
struct Proc {
    child: Child,
    addr: SocketAddr,
    log: PathBuf,
}

impl Proc {
    fn start(url: &str, dir: &Path, name: &str, lease_s: &str) -> Proc {
        let log = dir.join(format!("{name}.log"));
        let mut child = Command::new(env!("CARGO_BIN_EXE_ablation-planner"))
            .args(["serve", "--bind", "127.0.0.1:0", "--workers", "1"])
            .args(["--lease-s", lease_s, "--database-url", url])
            .arg("--data-dir")
            .arg(dir.join(name))
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(File::create(&log).unwrap())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let addr = line
            .trim()
            .strip_prefix("listening on ")
            .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
            .parse()
            .unwrap();
        Proc { child, addr, log }
    }

    fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.addr, path)
    }

    /// Job ids this instance logged as finished.
    fn finished(&self) -> Vec<String> {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        text.lines()
            .filter(|l| l.contains("job finished"))
            .filter_map(|l| {
                let i = l.find("job=")? + 4;
                Some(l[i..].split_whitespace().next()?.to_string())
            })
            .collect()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

async fn json_of(c: &Client, url: String) -> Value {
    c.get(url).send().await.unwrap().json().await.unwrap()
}

/// The result without its run time (the one field that differs between two runs).
fn plan_of(mut v: Value) -> Value {
    if let Some(s) = v["stats"].as_object_mut() {
        s.remove("runtime_s");
    }
    v
}

/// What a kill run shows.
struct KillRun {
    jobs: usize,
    succeeded: usize,
    /// Jobs some instance logged as finished (each should be, once).
    finished_once: usize,
    finished_twice: usize,
    rerun: usize,
    /// Longest a job of the killed instance waited between the kill and its new start.
    longest_stuck: Duration,
    took: Duration,
}

/// `n` instances x 1 worker, `jobs` jobs (seeds 1..), one instance killed once it runs a
/// job; every result is compared with `reference` (seed -> plan) where given.
async fn kill_run(
    db: &pg::TestDb,
    n: usize,
    jobs: usize,
    lease_s: &str,
    reference: &HashMap<u64, Value>,
) -> KillRun {
    let dir = tempfile::tempdir().unwrap();
    let mut procs: Vec<Proc> = (0..n)
        .map(|i| Proc::start(&db.url, dir.path(), &format!("i{i}"), lease_s))
        .collect();
    let c = Client::new();
    let t0 = Instant::now();
    let mut ids: Vec<(u64, String)> = Vec::new();
    for k in 0..jobs {
        let mut body = fast_job();
        let seed = (k % 8) as u64 + 1;
        body["seed"] = json!(seed);
        let p = &procs[k % n];
        let r = c.post(p.url("/v1/jobs")).json(&body).send().await.unwrap();
        assert_eq!(r.status(), 202);
        let v: Value = r.json().await.unwrap();
        ids.push((seed, v["id"].as_str().unwrap().to_string()));
    }
    // Kill instance 0 while it runs a job.
    let victim = procs.remove(0);
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let r = json_of(&c, victim.url("/readyz")).await;
        if r["workers_busy"] == 1 {
            break;
        }
        assert!(Instant::now() < deadline, "instance 0 never ran a job");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let mut victim = victim;
    victim.child.kill().unwrap();
    victim.child.wait().unwrap();
    let killed_at = chrono::Utc::now();

    let survivor = &procs[0];
    let deadline = Instant::now() + Duration::from_secs(600);
    let mut done: Vec<Value> = Vec::new();
    for (_, id) in &ids {
        loop {
            let v = json_of(&c, survivor.url(&format!("/v1/jobs/{id}"))).await;
            if matches!(
                v["state"].as_str(),
                Some("succeeded" | "failed" | "cancelled")
            ) {
                done.push(v);
                break;
            }
            assert!(Instant::now() < deadline, "job {id} did not finish: {v}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    let took = t0.elapsed();
    for ((seed, id), v) in ids.iter().zip(&done) {
        assert_eq!(v["state"], "succeeded", "{v}");
        if let Some(want) = reference.get(seed) {
            let got = json_of(&c, survivor.url(&format!("/v1/jobs/{id}/result"))).await;
            assert_eq!(plan_of(got), *want, "job {id} (seed {seed})");
        }
    }
    let mut finished: HashMap<String, usize> = HashMap::new();
    for p in procs.iter().chain(std::iter::once(&victim)) {
        for id in p.finished() {
            *finished.entry(id).or_default() += 1;
        }
    }
    let rerun: Vec<&Value> = done.iter().filter(|v| v["attempts"] != 1).collect();
    let longest_stuck = rerun
        .iter()
        .filter_map(|v| v["started_at"].as_str())
        .filter_map(|s| chrono::DateTime::parse_from_rfc3339(s).ok())
        .map(|s| {
            (s.with_timezone(&chrono::Utc) - killed_at)
                .to_std()
                .unwrap_or_default()
        })
        .max()
        .unwrap_or_default();
    KillRun {
        jobs: ids.len(),
        succeeded: done.iter().filter(|v| v["state"] == "succeeded").count(),
        finished_once: finished.values().filter(|&&n| n == 1).count(),
        finished_twice: finished.values().filter(|&&n| n > 1).count(),
        rerun: rerun.len(),
        longest_stuck,
        took,
    }
}

/// The plans one instance on its embedded store makes for seeds 1..=8.
async fn single_instance_plans() -> HashMap<u64, Value> {
    let s = TestServer::start(|_| {}).await;
    let mut out = HashMap::new();
    for seed in 1..=8u64 {
        let mut body = fast_job();
        body["seed"] = json!(seed);
        let id = s.submit(&body).await["id"].as_str().unwrap().to_string();
        s.wait_finished(&id, Duration::from_secs(60)).await;
        out.insert(
            seed,
            plan_of(s.get_json(&format!("/v1/jobs/{id}/result")).await),
        );
    }
    s.stop().await;
    out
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
    // measured by `scale_out_benchmark`, not asserted here.
}

/// 3 instances x 1 worker, 200 jobs, one killed mid-run (the default lease, 30 s).
/// `cargo test --release --test multi_instance -- --ignored --nocapture`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "a benchmark: minutes"]
async fn scale_out_benchmark() {
    let Some(db) = pg::test_db("scale_out_benchmark") else {
        return;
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
    assert_eq!(
        (r.succeeded, r.finished_once, r.finished_twice),
        (r.jobs, r.jobs, 0)
    );
    assert!(r.longest_stuck <= Duration::from_secs(30 + 5));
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
/// `cargo test --release --test multi_instance -- --ignored wakeup_benchmark --nocapture`.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
#[ignore = "a benchmark: seconds"]
async fn wakeup_benchmark() {
    let Some(db) = pg::test_db("wakeup_benchmark") else {
        return;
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
}
