//! Deliveries end to end on real listeners (127.0.0.1:0): a job's `callback` is POSTed to
//! a local receiver, signed per Standard Webhooks (checked here with the secret, by an
//! HMAC of our own), under one `webhook-id` over all retries; a receiver that answers 500
//! is retried with the backoff recorded in the job's view; callbacks and DICOMweb
//! deliveries the server cannot make are refused 422 naming the field; and the outbox
//! survives `kill -9` of the real binary between a job's end and its delivery, on SQLite
//! and on PostgreSQL (when `ABLATION_TEST_DATABASE_URL` names a server).

#[path = "common/http.rs"]
mod http;
#[path = "common/pg.rs"]
mod pg;

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use ablation_planner::service::delivery::{Prefix, Secret};
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::routing::post;
use base64::prelude::{Engine, BASE64_STANDARD};
use hmac::{Hmac, KeyInit, Mac};
use http::{fast_job, fields, problem, Binary, TestServer};
use serde_json::{json, Value};
use sha2::Sha256;

/// The secret of these tests, as a `--webhook-secret-file` holds it.
const SECRET: &str = "whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw";

/// One request the receiver got.
#[derive(Debug, Clone)]
struct Received {
    id: String,
    timestamp: String,
    signature: String,
    body: String,
}

#[derive(Default)]
struct Inbox {
    got: Mutex<Vec<Received>>,
    /// Answers 500 to this many requests first.
    fail_first: Mutex<usize>,
}

/// A webhook receiver on `addr` (port 0: any), recording every request.
struct Receiver {
    addr: SocketAddr,
    inbox: Arc<Inbox>,
    _server: tokio::task::JoinHandle<()>,
}

impl Receiver {
    async fn start(addr: &str, fail_first: usize) -> Receiver {
        let inbox = Arc::new(Inbox::default());
        *inbox.fail_first.lock().unwrap() = fail_first;
        let app = axum::Router::new()
            .route("/hook", post(receive))
            .with_state(inbox.clone());
        let listener = tokio::net::TcpListener::bind(addr).await.unwrap();
        let addr = listener.local_addr().unwrap();
        let server = tokio::spawn(async move {
            axum::serve(listener, app).await.unwrap();
        });
        Receiver {
            addr,
            inbox,
            _server: server,
        }
    }

    fn url(&self) -> String {
        format!("http://{}/hook", self.addr)
    }

    fn got(&self) -> Vec<Received> {
        self.inbox.got.lock().unwrap().clone()
    }

    /// Waits (at most `timeout`) until `n` requests have come.
    async fn wait_for(&self, n: usize, timeout: Duration) -> Vec<Received> {
        tokio::time::timeout(timeout, async {
            while self.got().len() < n {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
        .await
        .unwrap_or_else(|_| panic!("{} of {n} deliveries came", self.got().len()));
        self.got()
    }
}

async fn receive(
    State(inbox): State<Arc<Inbox>>,
    headers: HeaderMap,
    body: String,
) -> (StatusCode, &'static str) {
    let h = |k: &str| {
        headers
            .get(k)
            .and_then(|v| v.to_str().ok())
            .unwrap_or_default()
            .to_string()
    };
    inbox.got.lock().unwrap().push(Received {
        id: h("webhook-id"),
        timestamp: h("webhook-timestamp"),
        signature: h("webhook-signature"),
        body,
    });
    let mut left = inbox.fail_first.lock().unwrap();
    if *left > 0 {
        *left -= 1;
        (
            StatusCode::INTERNAL_SERVER_ERROR,
            "receiver is down for maintenance",
        )
    } else {
        (StatusCode::OK, "ok")
    }
}

/// Checks a request's signature as a receiver does: HMAC-SHA256 with the base64-decoded
/// secret over `id.timestamp.body`, base64, after `v1,`.
fn verify(r: &Received) {
    let key = BASE64_STANDARD
        .decode(SECRET.strip_prefix("whsec_").unwrap())
        .unwrap();
    let mut mac = Hmac::<Sha256>::new_from_slice(&key).unwrap();
    mac.update(format!("{}.{}.{}", r.id, r.timestamp, r.body).as_bytes());
    let want = format!("v1,{}", BASE64_STANDARD.encode(mac.finalize().into_bytes()));
    assert!(r.timestamp.parse::<i64>().is_ok(), "{r:?}");
    assert_eq!(r.signature, want, "signature of {r:?}");
}

/// A server whose callbacks may go to `prefix`, signing with [`SECRET`].
async fn server_allowing(prefix: &str, attempts: u32) -> TestServer {
    let prefix = Prefix::parse(prefix).unwrap();
    TestServer::start(move |c| {
        c.delivery.secret = Some(Secret::parse(SECRET).unwrap());
        c.delivery.webhook_allow = vec![prefix];
        c.delivery.attempts = attempts;
    })
    .await
}

fn with_callback(url: &str) -> Value {
    let mut job = fast_job();
    job["callback"] = json!({ "url": url });
    job
}

/// The job's deliveries once `done` holds for them.
async fn wait_deliveries(s: &TestServer, id: &str, done: impl Fn(&[Value]) -> bool) -> Value {
    s.wait_job(id, Duration::from_secs(60), |v| {
        v["deliveries"]
            .as_array()
            .is_some_and(|d| !d.is_empty() && done(d.as_slice()))
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn signed_webhooks_keep_their_id_over_retries_until_a_2xx() {
    let rx = Receiver::start("127.0.0.1:0", 2).await;
    let s = server_allowing(&format!("http://{}/", rx.addr), 16).await;
    let job = s.submit(&with_callback(&rx.url())).await;
    let id = job["id"].as_str().unwrap().to_string();
    // Until the job ends it owes nothing yet.
    assert!(
        job["deliveries"].is_null() || job["deliveries"] == json!([]),
        "{job}"
    );

    // The first answer (500) is recorded with the next attempt's due time.
    let v = wait_deliveries(&s, &id, |d| {
        d[0]["attempts"].as_u64() >= Some(1) && d[0]["last_error"].is_string()
    })
    .await;
    let d = &v["deliveries"][0];
    assert_eq!(d["target"], "webhook", "{v}");
    assert!(d.get("format").is_none(), "{d}");
    let err = d["last_error"].as_str().unwrap();
    assert!(
        err.contains("500") && err.contains("receiver is down for maintenance"),
        "{err}"
    );
    if d["state"] == "pending" {
        // Due after the job's end: the backoff, as the store holds it.
        let next = d["next_attempt_at"].as_str().unwrap();
        assert!(next > v["finished_at"].as_str().unwrap(), "{v}");
    }

    let v = wait_deliveries(&s, &id, |d| d[0]["state"] == "delivered").await;
    let d = &v["deliveries"][0];
    assert_eq!(d["attempts"], 3, "{d}");
    assert!(
        d["delivered_at"].is_string() && d["next_attempt_at"].is_null(),
        "{d}"
    );
    let got = rx.got();
    assert_eq!(got.len(), 3, "{got:?}");
    for r in &got {
        verify(r);
        // One id over every retry: the delivery's.
        assert_eq!(r.id, d["id"].as_str().unwrap());
        assert_eq!(r.body, got[0].body, "the same body on every retry");
    }
    let body: Value = serde_json::from_str(&got[0].body).unwrap();
    assert_eq!(body["type"], "job.succeeded", "{body}");
    assert_eq!(body["timestamp"], v["finished_at"], "{body}");
    let data = &body["data"];
    assert_eq!(data["id"], id.as_str());
    assert_eq!(data["state"], "succeeded");
    assert_eq!(data["links"]["result"], format!("/v1/jobs/{id}/result"));
    assert!(data["metrics"]["cost"].is_number(), "{data}");
    assert!(data["metrics"].get("histogram").is_none(), "{data}");
    assert!(
        data["cuts"].is_u64() && data["stop_reason"].is_string(),
        "{data}"
    );

    let metrics = s.get("/metrics").await.text().await.unwrap();
    for line in [
        "ablation_deliveries_total{target=\"webhook\",outcome=\"retried\"} 2",
        "ablation_deliveries_total{target=\"webhook\",outcome=\"delivered\"} 1",
        "ablation_deliveries_total{target=\"webhook\",outcome=\"failed\"} 0",
    ] {
        assert!(metrics.contains(line), "no {line} in\n{metrics}");
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_receiver_that_never_accepts_fails_the_delivery_after_its_attempts() {
    let rx = Receiver::start("127.0.0.1:0", usize::MAX).await;
    let s = server_allowing(&format!("http://{}/hook", rx.addr), 2).await;
    let id = s.submit(&with_callback(&rx.url())).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let v = wait_deliveries(&s, &id, |d| d[0]["state"] == "failed").await;
    let d = &v["deliveries"][0];
    assert_eq!(d["attempts"], 2, "{d}");
    assert!(
        d["next_attempt_at"].is_null() && d["delivered_at"].is_null(),
        "{d}"
    );
    assert!(d["last_error"].as_str().unwrap().contains("500"), "{d}");
    assert_eq!(rx.got().len(), 2);
    let metrics = s.get("/metrics").await.text().await.unwrap();
    assert!(
        metrics.contains("ablation_deliveries_total{target=\"webhook\",outcome=\"failed\"} 1"),
        "{metrics}"
    );
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deliveries_the_server_cannot_make_are_refused_naming_the_field() {
    let s = server_allowing("http://127.0.0.1:9/hooks", 16).await;
    for (url, why) in [
        ("https://evil.example/hooks", "not under an allowed prefix"),
        (
            "http://127.0.0.1:9/hooksmith",
            "not under an allowed prefix",
        ),
        (
            "http://127.0.0.1.evil.example:9/hooks",
            "not under an allowed prefix",
        ),
        ("http://user:pw@127.0.0.1:9/hooks", "user name"),
        ("ftp://127.0.0.1:9/hooks", "http or https"),
        ("/hooks", "absolute URL"),
    ] {
        let p = problem(s.post("/v1/jobs", &with_callback(url)).await, 422).await;
        assert_eq!(fields(&p), ["callback.url"], "{url}: {p}");
        assert!(p.to_string().contains(why), "{url}: {p}");
    }
    // Under the prefix: accepted.
    s.submit(&with_callback("http://127.0.0.1:9/hooks/a")).await;
    // The callback's shape is the request's: unknown members are named.
    let mut job = with_callback("http://127.0.0.1:9/hooks");
    job["callback"]["secret"] = json!("x");
    let p = problem(s.post("/v1/jobs", &job).await, 422).await;
    assert!(fields(&p).iter().any(|f| f.starts_with("callback")), "{p}");
    // No PACS configured: DICOMweb deliveries are refused, beside a bad plan field.
    let mut job = fast_job();
    job["deliver"] = json!({"dicomweb": ["rtstruct", "seg"]});
    job["deadline_s"] = json!(-1.0);
    let p = problem(s.post("/v1/jobs", &job).await, 422).await;
    assert_eq!(fields(&p), ["deadline_s", "deliver.dicomweb"], "{p}");
    let mut job = fast_job();
    job["deliver"] = json!({"dicomweb": ["rtstruct"]});
    let p = problem(s.post("/v1/jobs", &job).await, 422).await;
    assert_eq!(fields(&p), ["deliver.dicomweb"], "{p}");
    assert!(p.to_string().contains("--dicomweb-url"), "{p}");
    let mut job = fast_job();
    job["deliver"] = json!({"dicomweb": ["nifti"]});
    let p = problem(s.post("/v1/jobs", &job).await, 422).await;
    assert!(fields(&p)[0].starts_with("deliver.dicomweb"), "{p}");
    s.stop().await;

    // With a PACS, a job not planned on an imported problem cannot be exported.
    let s =
        TestServer::start(|c| c.dicomweb_url = Some("http://127.0.0.1:9/dicom-web".into())).await;
    let mut job = fast_job();
    job["deliver"] = json!({"dicomweb": ["seg"]});
    let p = problem(s.post("/v1/jobs", &job).await, 422).await;
    assert_eq!(fields(&p), ["deliver.dicomweb"], "{p}");
    assert!(p.to_string().contains("imported"), "{p}");
    // Without an allow-list every callback is refused, saying why.
    let p = problem(
        s.post("/v1/jobs", &with_callback("http://127.0.0.1:9/hooks"))
            .await,
        422,
    )
    .await;
    assert_eq!(fields(&p), ["callback.url"], "{p}");
    assert!(p.to_string().contains("--webhook-allow"), "{p}");
    // A job that asks for nothing shows no deliveries.
    let id = s.submit(&fast_job()).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let v = s.wait_finished(&id, Duration::from_secs(60)).await;
    assert_eq!(v["deliveries"], json!([]), "{v}");
    s.stop().await;
}

/// A free port on 127.0.0.1 with nothing listening on it (yet).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The real binary with the receiver down: the job succeeds and its delivery fails (no
/// answer); `kill -9`; the binary again on the same store with the receiver up: the
/// delivery arrives, under the id it had before the kill, signed.
async fn delivery_survives_kill9(store_args: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let secret = dir.path().join("webhook.secret");
    std::fs::write(&secret, format!("{SECRET}\n")).unwrap();
    let port = free_port();
    let prefix = format!("http://127.0.0.1:{port}/");
    let mut args = vec![
        "--workers",
        "1",
        "--webhook-secret-file",
        secret.to_str().unwrap(),
        "--webhook-allow",
        &prefix,
    ];
    args.extend_from_slice(store_args);
    let data = dir.path().join("data");
    let a = Binary::start(&data, &args);
    let client = reqwest::Client::new();
    let id = a
        .submit(&with_callback(&format!("http://127.0.0.1:{port}/hook")))
        .await;
    let job_url = a.url(&format!("/v1/jobs/{id}"));
    let before = tokio::time::timeout(Duration::from_secs(60), async {
        loop {
            let v: Value = client
                .get(&job_url)
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            if v["deliveries"][0]["last_error"].is_string() {
                return v;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
    .expect("the job ends and its first delivery attempt fails");
    assert_eq!(before["state"], "succeeded", "{before}");
    let d = &before["deliveries"][0];
    assert_eq!(d["state"], "pending", "{before}");
    assert!(
        d["last_error"].as_str().unwrap().contains("no answer"),
        "{d}"
    );
    let delivery_id = d["id"].as_str().unwrap().to_string();
    a.kill9();

    let rx = Receiver::start(&format!("127.0.0.1:{port}"), 0).await;
    let b = Binary::start(&data, &args);
    let got = rx.wait_for(1, Duration::from_secs(60)).await;
    for r in &got {
        verify(r);
        assert_eq!(r.id, delivery_id, "the id it had before the kill");
    }
    let body: Value = serde_json::from_str(&got[0].body).unwrap();
    assert_eq!(body["data"]["id"], id.as_str());
    let job_url = b.url(&format!("/v1/jobs/{id}"));
    let after = tokio::time::timeout(Duration::from_secs(30), async {
        loop {
            let v: Value = client
                .get(&job_url)
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            if v["deliveries"][0]["state"] == "delivered" {
                return v;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
    .expect("the delivery is recorded as delivered");
    assert_eq!(after["deliveries"].as_array().unwrap().len(), 1, "{after}");
    b.kill9();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_outbox_delivers_after_kill9_on_sqlite() {
    delivery_survives_kill9(&[]).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_outbox_delivers_after_kill9_on_postgres() {
    let Some(db) = pg::test_db("the_outbox_delivers_after_kill9_on_postgres") else {
        return;
    };
    delivery_survives_kill9(&["--database-url", &db.url]).await;
}

/// What a STOW-RS endpoint of our own got: the content type and body of each request.
#[derive(Default)]
struct Pacs {
    got: Mutex<Vec<(String, Vec<u8>)>>,
}

async fn stow(
    State(pacs): State<Arc<Pacs>>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> (StatusCode, &'static str) {
    let ct = headers
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or_default()
        .to_string();
    let mut got = pacs.got.lock().unwrap();
    got.push((ct, body.to_vec()));
    if got.len() == 1 {
        (StatusCode::SERVICE_UNAVAILABLE, "PACS busy, retry later")
    } else {
        // As a PACS answers (PS3.18 STOW-RS): the one instance of the request stored, in
        // the Referenced SOP Sequence (0008,1199).
        (
            StatusCode::OK,
            r#"{"00081199": {"vr": "SQ", "Value": [{"00081155": {"vr": "UI", "Value": ["2.25.1"]}}]}}"#,
        )
    }
}

/// A job planned on an imported RT Structure Set with `deliver.dicomweb` (an export named
/// twice is delivered once): once it succeeds both exports are STOWed to `--dicomweb-url` (here an endpoint of this test, which refuses
/// the first request), each the instance the export route serves, and the refusal is the
/// first attempt's `last_error`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dicomweb_deliveries_store_the_exports_and_keep_the_pacs_answer() {
    let pacs = Arc::new(Pacs::default());
    let app = axum::Router::new()
        .route("/dicom-web/studies", post(stow))
        .with_state(pacs.clone());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let root = format!("http://{}/dicom-web", listener.local_addr().unwrap());
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    let s = TestServer::start(move |c| c.dicomweb_url = Some(root)).await;

    let file = std::fs::read(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/imaging/rtstruct.dcm"),
    )
    .unwrap();
    let grid: Vec<f64> = (-12..=12).map(f64::from).collect();
    let options = json!({"target": "GTV", "avoid": "Vessel", "grid": {"x": grid, "y": grid},
        "frame": {"origin": [10.0, -20.0, 41.0], "u": [1.0, 0.0, 0.0], "v": [0.0, 1.0, 0.0]}});
    let form = reqwest::multipart::Form::new()
        .part(
            "file",
            reqwest::multipart::Part::bytes(file).file_name("rtstruct.dcm"),
        )
        .text("options", options.to_string());
    let r = s
        .client
        .post(s.url("/v1/imports"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let imported: Value = r.json().await.unwrap();
    let job = json!({"problem": imported["problem"],
                     "planner": {"kind": "nonlinear-opt", "max_rounds": 5},
                     "deliver": {"dicomweb": ["rtstruct", "seg", "rtstruct"]}});
    let id = s.submit(&job).await["id"].as_str().unwrap().to_string();
    let v = s
        .wait_job(&id, Duration::from_secs(120), |v| {
            v["deliveries"]
                .as_array()
                .is_some_and(|d| d.len() == 2 && d.iter().all(|d| d["state"] == "delivered"))
        })
        .await;
    assert_eq!(v["state"], "succeeded", "{v}");
    let ds = v["deliveries"].as_array().unwrap();
    assert_eq!(
        ds.iter().map(|d| d["format"].clone()).collect::<Vec<_>>(),
        [json!("rtstruct"), json!("seg")]
    );
    assert!(ds.iter().all(|d| d["target"] == "dicomweb"), "{v}");
    // What the PACS answered it stored.
    assert!(ds.iter().all(|d| d["sop_instance_uid"] == "2.25.1"), "{v}");
    // The refused request was retried: its delivery took two attempts and kept the answer.
    let retried: Vec<&Value> = ds.iter().filter(|d| d["attempts"] == 2).collect();
    assert_eq!(retried.len(), 1, "{v}");
    let err = retried[0]["last_error"].as_str().unwrap();
    assert!(err.contains("503") && err.contains("PACS busy"), "{err}");

    let got = pacs.got.lock().unwrap().clone();
    assert_eq!(got.len(), 3);
    for (ct, _) in &got {
        assert!(
            ct.starts_with("multipart/related") && ct.contains("application/dicom"),
            "{ct}"
        );
    }
    for path in ["rtstruct.dcm", "seg.dcm"] {
        let export = s
            .get(&format!("/v1/jobs/{id}/export.{path}"))
            .await
            .bytes()
            .await
            .unwrap();
        let stored = got
            .iter()
            .filter(|(_, body)| body.windows(export.len()).any(|w| w == &export[..]))
            .count();
        assert!(stored >= 1, "{path}: no STOW request held the export");
    }
    s.stop().await;
}
