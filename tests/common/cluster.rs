//! A cluster of instances on one PostgreSQL for the multi-instance tests and the
//! benchmark (`benches/multi_instance.rs`): the real binary as a child process, a run of
//! jobs with one instance killed mid-run, and the plans one instance makes for reference.
#![allow(dead_code)]

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use reqwest::Client;
use serde_json::{json, Value};

use crate::http::{fast_job, TestServer};
use crate::pg;

/// An in-process instance on the database `url`.
pub async fn instance(url: &str, workers: usize) -> TestServer {
    let url = url.to_string();
    TestServer::start(move |c| {
        *c = c.clone().shared(Some(url));
        c.workers = workers;
    })
    .await
}

/// The real binary on the database `url`, its log (at info) in `log`.
pub struct Proc {
    pub child: Child,
    addr: SocketAddr,
    log: PathBuf,
}

impl Proc {
    pub fn start(url: &str, dir: &Path, name: &str, lease_s: &str) -> Proc {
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

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.addr, path)
    }

    /// Job ids this instance logged as finished.
    pub fn finished(&self) -> Vec<String> {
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

pub async fn json_of(c: &Client, url: String) -> Value {
    c.get(url).send().await.unwrap().json().await.unwrap()
}

/// The result without its run time (the one field that differs between two runs).
pub fn plan_of(mut v: Value) -> Value {
    if let Some(s) = v["stats"].as_object_mut() {
        s.remove("runtime_s");
    }
    v
}

/// What a kill run shows.
pub struct KillRun {
    pub jobs: usize,
    pub succeeded: usize,
    /// Jobs some instance logged as finished (each should be, once).
    pub finished_once: usize,
    pub finished_twice: usize,
    pub rerun: usize,
    /// Longest a job of the killed instance waited between the kill and its new start.
    pub longest_stuck: Duration,
    pub took: Duration,
}

/// `n` instances x 1 worker, `jobs` jobs (seeds 1..), one instance killed once it runs a
/// job; every result is compared with `reference` (seed -> plan) where given.
pub async fn kill_run(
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
pub async fn single_instance_plans() -> HashMap<u64, Value> {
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
