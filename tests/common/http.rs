//! Helpers of the HTTP tests: a service on a real listener (127.0.0.1:0), in-process or as
//! the real binary, and a few assertions. Included with `#[path = "common/http.rs"] mod http;`.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use ablation_planner::service::{self, Config};
use reqwest::{Client, Response, StatusCode};
use serde_json::{json, Value};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

/// A quick job (a few hundred ms): square well, small trees, three rounds.
pub fn fast_job() -> Value {
    json!({"scenario": "square-well", "planner": {"kind": "graph-search", "k_f": 2000, "max_rounds": 3}})
}

/// A job that runs for minutes unless cancelled.
pub fn slow_job() -> Value {
    json!({"scenario": "square-well", "planner": {"kind": "graph-search", "k_f": 5_000_000, "max_rounds": 500}})
}

/// The service running in this process on 127.0.0.1:0.
pub struct TestServer {
    pub addr: SocketAddr,
    pub client: Client,
    pub data_dir: PathBuf,
    _tmp: Option<tempfile::TempDir>,
    stop: Option<oneshot::Sender<()>>,
    handle: Option<JoinHandle<Result<(), service::ServiceError>>>,
}

impl TestServer {
    /// A fresh data directory; `edit` adjusts the configuration.
    pub async fn start(edit: impl FnOnce(&mut Config)) -> TestServer {
        let tmp = tempfile::tempdir().unwrap();
        let mut s = TestServer::start_in(tmp.path(), edit).await;
        s._tmp = Some(tmp);
        s
    }

    /// On an existing data directory (a restart).
    pub async fn start_in(dir: &Path, edit: impl FnOnce(&mut Config)) -> TestServer {
        let mut cfg = Config::new(dir);
        cfg.workers = 1;
        edit(&mut cfg);
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (tx, rx) = oneshot::channel::<()>();
        let handle = tokio::spawn(service::serve(listener, cfg, async move {
            let _ = rx.await;
        }));
        let s = TestServer {
            addr,
            client: Client::new(),
            data_dir: dir.to_path_buf(),
            _tmp: None,
            stop: Some(tx),
            handle: Some(handle),
        };
        s.wait_healthy().await;
        s
    }

    async fn wait_healthy(&self) {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(10) {
            if let Ok(r) = self.client.get(self.url("/healthz")).send().await {
                if r.status().is_success() {
                    return;
                }
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        panic!("the service did not come up");
    }

    /// Graceful shutdown; returns the data directory (kept alive by the caller's TempDir).
    pub async fn stop(mut self) -> Option<tempfile::TempDir> {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(h) = self.handle.take() {
            tokio::time::timeout(Duration::from_secs(30), h)
                .await
                .expect("the service stops within 30 s")
                .unwrap()
                .unwrap();
        }
        self._tmp.take()
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.addr, path)
    }

    pub async fn get(&self, path: &str) -> Response {
        self.client.get(self.url(path)).send().await.unwrap()
    }

    pub async fn post(&self, path: &str, body: &Value) -> Response {
        self.client
            .post(self.url(path))
            .json(body)
            .send()
            .await
            .unwrap()
    }

    pub async fn delete(&self, path: &str) -> Response {
        self.client.delete(self.url(path)).send().await.unwrap()
    }

    pub async fn get_json(&self, path: &str) -> Value {
        let r = self.get(path).await;
        assert_eq!(r.status(), StatusCode::OK, "GET {path}");
        r.json().await.unwrap()
    }

    /// Submits a job and returns its resource (asserting 202 and Location).
    pub async fn submit(&self, job: &Value) -> Value {
        let r = self.post("/v1/jobs", job).await;
        assert_eq!(
            r.status(),
            StatusCode::ACCEPTED,
            "submit: {}",
            r.text().await.unwrap()
        );
        let loc = r.headers()["location"].to_str().unwrap().to_string();
        let v: Value = r.json().await.unwrap();
        assert_eq!(loc, format!("/v1/jobs/{}", v["id"].as_str().unwrap()));
        v
    }

    /// Polls a job until `done(job)` holds (panics after `timeout`).
    pub async fn wait_job(
        &self,
        id: &str,
        timeout: Duration,
        done: impl Fn(&Value) -> bool,
    ) -> Value {
        let t0 = Instant::now();
        loop {
            let v = self.get_json(&format!("/v1/jobs/{id}")).await;
            if done(&v) {
                return v;
            }
            assert!(
                t0.elapsed() < timeout,
                "job {id} did not get there in {timeout:?}: {v}"
            );
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
    }

    pub async fn wait_finished(&self, id: &str, timeout: Duration) -> Value {
        self.wait_job(id, timeout, |v| {
            matches!(
                v["state"].as_str(),
                Some("succeeded" | "failed" | "cancelled")
            )
        })
        .await
    }
}

/// Asserts a problem+json answer with `status` and returns its body.
pub async fn problem(r: Response, status: u16) -> Value {
    let got = r.status().as_u16();
    let ct = r
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    let text = r.text().await.unwrap();
    assert_eq!(got, status, "status: {text}");
    assert!(
        ct.starts_with("application/problem+json"),
        "content-type {ct:?}: {text}"
    );
    let v: Value = serde_json::from_str(&text).unwrap();
    for k in ["type", "title", "detail"] {
        assert!(v[k].is_string(), "problem without {k}: {v}");
    }
    assert_eq!(v["status"], status, "{v}");
    v
}

/// The field names of a validation problem.
pub fn fields(p: &Value) -> Vec<String> {
    p["errors"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|e| e["field"].as_str().unwrap_or("").to_string())
                .collect()
        })
        .unwrap_or_default()
}

/// The real binary, serving on a free port; killed on drop.
pub struct Binary {
    pub child: Child,
    pub addr: SocketAddr,
}

impl Binary {
    pub fn start(data_dir: &Path, extra: &[&str]) -> Binary {
        Binary::start_env(data_dir, extra, &[])
    }

    /// [`Binary::start`] with these environment variables set too.
    pub fn start_env(data_dir: &Path, extra: &[&str], env: &[(&str, &str)]) -> Binary {
        let mut child = Command::new(env!("CARGO_BIN_EXE_ablation-planner"))
            .args(["serve", "--bind", "127.0.0.1:0", "--data-dir"])
            .arg(data_dir)
            .args(extra)
            .env("RUST_LOG", "warn")
            .envs(env.iter().copied())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let mut line = String::new();
        BufReader::new(stdout).read_line(&mut line).unwrap();
        let addr = line
            .trim()
            .strip_prefix("listening on ")
            .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
            .parse()
            .unwrap();
        Binary { child, addr }
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.addr, path)
    }

    /// POST /v1/jobs: asserts 202 and returns the job's id.
    pub async fn submit(&self, job: &Value) -> String {
        let r = Client::new()
            .post(self.url("/v1/jobs"))
            .json(job)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 202);
        let v: Value = r.json().await.unwrap();
        v["id"].as_str().unwrap().to_string()
    }

    /// SIGKILL: no shutdown code runs.
    pub fn kill9(mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }

    /// SIGTERM, then waits for the exit status.
    pub fn terminate(mut self, timeout: Duration) -> std::process::ExitStatus {
        let ok = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(ok.success());
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s;
            }
            assert!(
                t0.elapsed() < timeout,
                "no exit within {timeout:?} of SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Binary {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
