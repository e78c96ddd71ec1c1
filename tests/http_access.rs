//! Access control through the real server: API keys with scopes (401 / 403 per route
//! class), `submitted_by`, who may cancel or delete what, the audit log and its paging,
//! per-key rate limits (429 with Retry-After), 413 read every time for a streamed body
//! over the limit, and the security headers of pages, assets and the API.

#[path = "common/http.rs"]
mod http;

use std::time::Duration;

use ablation_planner::service::keys::{ApiKey, Scope};
use base64::Engine;
use http::{fast_job, problem, TestServer};
use reqwest::{Method, Response};
use serde_json::{json, Value};
use sha2::{Digest, Sha256};

const READER: &str = "reader-secret";
const ROBOT_A: &str = "robot-a-secret";
const ROBOT_B: &str = "robot-b-secret";
const ROOT: &str = "root-secret";
/// The single `--api-key`: an admin named `admin`.
const SINGLE: &str = "single-secret";

fn keys() -> Vec<ApiKey> {
    vec![
        ApiKey::from_secret("reader", Scope::Read, READER),
        ApiKey::from_secret("robot-a", Scope::Submit, ROBOT_A),
        ApiKey::from_secret("robot-b", Scope::Submit, ROBOT_B),
        ApiKey::from_secret("root", Scope::Admin, ROOT),
    ]
}

async fn keyed_server() -> TestServer {
    TestServer::start(|c| {
        // Jobs stay queued: a cancel is complete at once.
        c.workers = 0;
        c.api_keys = keys();
        c.api_key = Some(SINGLE.into());
    })
    .await
}

fn session_req() -> Value {
    json!({"scenario": "square-well", "planner": {"kind": "graph-search", "k_f": 2000, "max_cuts": 12}, "seed": 3})
}

/// A request with `key` (None: without Authorization) and a JSON body for POSTs.
async fn call(s: &TestServer, key: Option<&str>, method: Method, path: &str) -> Response {
    let mut rb = s.client.request(method.clone(), s.url(path));
    if let Some(k) = key {
        rb = rb.bearer_auth(k);
    }
    if method == Method::POST {
        let body = match path {
            "/v1/sessions" => session_req(),
            "/v1/simulate" => json!({"scenario": "square-well", "cuts": []}),
            _ => fast_job(),
        };
        rb = rb.json(&body);
    }
    rb.send().await.unwrap()
}

async fn json_of(r: Response, status: u16) -> Value {
    let got = r.status().as_u16();
    let text = r.text().await.unwrap();
    assert_eq!(got, status, "{text}");
    serde_json::from_str(&text).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_known_key_401_and_the_public_routes_stay_open() {
    let s = keyed_server().await;
    let id = "9a0c8d8e-4f4b-4a55-8a3e-5b1f6a9f0c11";
    let guarded = [
        (Method::GET, "/v1/jobs".to_string()),
        (Method::POST, "/v1/jobs".to_string()),
        (Method::GET, format!("/v1/jobs/{id}")),
        (Method::DELETE, format!("/v1/jobs/{id}")),
        (Method::POST, "/v1/sessions".to_string()),
        (Method::POST, "/v1/simulate".to_string()),
        (Method::GET, "/v1/scenarios".to_string()),
        (Method::GET, "/v1/audit".to_string()),
        (Method::GET, "/metrics".to_string()),
    ];
    for (m, path) in &guarded {
        for key in [None, Some("not-a-key"), Some("")] {
            let r = call(&s, key, m.clone(), path).await;
            assert_eq!(
                r.headers()["www-authenticate"],
                "Bearer realm=\"ablation-planner\"",
                "{m} {path}"
            );
            problem(r, 401).await;
        }
    }
    for path in ["/healthz", "/readyz", "/openapi.yaml", "/"] {
        let r = s.get(path).await;
        assert_eq!(r.status(), 200, "{path} is public");
    }
    // The single --api-key is an admin named `admin`.
    let job = json_of(call(&s, Some(SINGLE), Method::POST, "/v1/jobs").await, 202).await;
    assert_eq!(job["submitted_by"], "admin");
    json_of(call(&s, Some(SINGLE), Method::GET, "/v1/audit").await, 200).await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_scope_gets_its_route_classes_and_403_for_the_rest() {
    let s = keyed_server().await;
    let job = json_of(call(&s, Some(ROBOT_A), Method::POST, "/v1/jobs").await, 202).await;
    let job_path = format!("/v1/jobs/{}", job["id"].as_str().unwrap());
    // (method, path, lowest scope allowed)
    let table = [
        (Method::GET, "/v1/jobs".to_string(), Scope::Read),
        (Method::GET, job_path.clone(), Scope::Read),
        (Method::GET, "/v1/scenarios".to_string(), Scope::Read),
        (Method::GET, "/metrics".to_string(), Scope::Read),
        (Method::POST, "/v1/jobs".to_string(), Scope::Submit),
        (Method::POST, "/v1/simulate".to_string(), Scope::Submit),
        (Method::POST, "/v1/sessions".to_string(), Scope::Submit),
        (Method::POST, "/v1/imports".to_string(), Scope::Submit),
        (Method::GET, "/v1/audit".to_string(), Scope::Admin),
    ];
    for (key, scope) in [
        (READER, Scope::Read),
        (ROBOT_B, Scope::Submit),
        (ROOT, Scope::Admin),
    ] {
        for (m, path, need) in &table {
            let r = call(&s, Some(key), m.clone(), path).await;
            if scope < *need {
                let p = problem(r, 403).await;
                assert_eq!(p["type"], "urn:ablation-planner:problem:forbidden");
                assert!(p["detail"].as_str().unwrap().contains(need.as_str()), "{p}");
            } else {
                // Allowed: whatever the route answers, it is not an access refusal (the
                // import without a multipart body is a 4xx of its own).
                let st = r.status().as_u16();
                assert!(
                    ![401, 403].contains(&st),
                    "{key} {m} {path}: {st} {}",
                    r.text().await.unwrap()
                );
            }
        }
    }
    // A read key cannot cancel, even its view of the job is fine.
    problem(call(&s, Some(READER), Method::DELETE, &job_path).await, 403).await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submitted_by_is_recorded_and_only_the_owner_or_an_admin_may_cancel_or_delete() {
    let s = keyed_server().await;
    let a = json_of(call(&s, Some(ROBOT_A), Method::POST, "/v1/jobs").await, 202).await;
    let b = json_of(call(&s, Some(ROBOT_B), Method::POST, "/v1/jobs").await, 202).await;
    assert_eq!(a["submitted_by"], "robot-a");
    assert_eq!(b["submitted_by"], "robot-b");
    let (a_path, b_path) = (
        format!("/v1/jobs/{}", a["id"].as_str().unwrap()),
        format!("/v1/jobs/{}", b["id"].as_str().unwrap()),
    );
    let seen = json_of(call(&s, Some(READER), Method::GET, &a_path).await, 200).await;
    assert_eq!(seen["submitted_by"], "robot-a");
    let list = json_of(call(&s, Some(READER), Method::GET, "/v1/jobs").await, 200).await;
    let by: Vec<(String, String)> = list["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| {
            (
                j["id"].as_str().unwrap().to_string(),
                j["submitted_by"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    assert!(by.contains(&(a["id"].as_str().unwrap().into(), "robot-a".into())));
    assert!(by.contains(&(b["id"].as_str().unwrap().into(), "robot-b".into())));

    // robot-b may not cancel robot-a's job; robot-a may; root may cancel robot-b's.
    let p = problem(call(&s, Some(ROBOT_B), Method::DELETE, &a_path).await, 403).await;
    assert!(p["detail"].as_str().unwrap().contains("robot-a"), "{p}");
    let v = json_of(call(&s, Some(ROBOT_A), Method::DELETE, &a_path).await, 200).await;
    assert_eq!(v["state"], "cancelled");
    let v = json_of(call(&s, Some(ROOT), Method::DELETE, &b_path).await, 200).await;
    assert_eq!(v["state"], "cancelled");
    assert_eq!(v["submitted_by"], "robot-b");

    // Sessions: the same rule for stepping and deleting.
    let sess = json_of(
        call(&s, Some(ROBOT_A), Method::POST, "/v1/sessions").await,
        201,
    )
    .await;
    assert_eq!(sess["submitted_by"], "robot-a");
    let sess_path = format!("/v1/sessions/{}", sess["id"].as_str().unwrap());
    let shown = json_of(call(&s, Some(READER), Method::GET, &sess_path).await, 200).await;
    assert_eq!(shown["submitted_by"], "robot-a");
    problem(
        call(&s, Some(ROBOT_B), Method::DELETE, &sess_path).await,
        403,
    )
    .await;
    let r = s
        .client
        .post(s.url(&format!("{sess_path}/observations")))
        .bearer_auth(ROBOT_B)
        .json(&json!({"heights": []}))
        .send()
        .await
        .unwrap();
    problem(r, 403).await;
    let r = call(&s, Some(ROOT), Method::DELETE, &sess_path).await;
    assert_eq!(r.status(), 204);
    problem(call(&s, Some(ROOT), Method::GET, &sess_path).await, 404).await;

    // The audit log saw all of it, with the key names, oldest first.
    let entries = all_audit(&s, ROOT, 2).await;
    let got: Vec<(String, String, Option<String>, u64)> = entries
        .iter()
        .map(|e| {
            (
                e["action"].as_str().unwrap().to_string(),
                e["actor"].as_str().unwrap_or("").to_string(),
                e["target"].as_str().map(String::from),
                e["status"].as_u64().unwrap(),
            )
        })
        .collect();
    let id = |v: &Value| Some(v["id"].as_str().unwrap().to_string());
    let want = vec![
        ("submit_job", "robot-a", id(&a), 202),
        ("submit_job", "robot-b", id(&b), 202),
        ("cancel_job", "robot-b", id(&a), 403),
        ("cancel_job", "robot-a", id(&a), 200),
        ("cancel_job", "root", id(&b), 200),
        ("create_session", "robot-a", id(&sess), 201),
        ("delete_session", "robot-b", id(&sess), 403),
        ("observe_session", "robot-b", id(&sess), 403),
        ("delete_session", "root", id(&sess), 204),
    ];
    let want: Vec<(String, String, Option<String>, u64)> = want
        .into_iter()
        .map(|(a, k, t, st)| (a.to_string(), k.to_string(), t, st))
        .collect();
    assert_eq!(got, want);
    for e in &entries {
        assert_eq!(e["client_ip"], "127.0.0.1", "{e}");
        assert!(e["at"].as_str().unwrap().ends_with('Z'), "{e}");
    }
    s.stop().await;
}

/// Every audit entry, following `next` links `limit` at a time (checking each page).
async fn all_audit(s: &TestServer, key: &str, limit: usize) -> Vec<Value> {
    let mut out = Vec::new();
    let mut next = Some(format!("/v1/audit?limit={limit}"));
    let mut pages = 0;
    while let Some(url) = next {
        let page = json_of(call(s, Some(key), Method::GET, &url).await, 200).await;
        let entries = page["entries"].as_array().unwrap();
        assert!(entries.len() <= limit, "{page}");
        if page["next"].is_string() {
            assert_eq!(entries.len(), limit, "only a full page has a next: {page}");
        }
        out.extend(entries.iter().cloned());
        next = page["next"].as_str().map(String::from);
        pages += 1;
        assert!(pages < 100, "paging does not end");
    }
    let seqs: Vec<i64> = out.iter().map(|e| e["seq"].as_i64().unwrap()).collect();
    assert!(
        seqs.windows(2).all(|w| w[0] < w[1]),
        "oldest first: {seqs:?}"
    );
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_keys_the_service_is_open_and_the_audit_log_names_no_key() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let job = s.submit(&fast_job()).await;
    assert_eq!(job["submitted_by"], Value::Null);
    let id = job["id"].as_str().unwrap();
    let r = s.delete(&format!("/v1/jobs/{id}")).await;
    assert_eq!(r.status(), 200);
    let page = s.get_json("/v1/audit").await;
    let e = page["entries"].as_array().unwrap();
    assert_eq!(e.len(), 2, "{page}");
    assert_eq!(e[0]["action"], "submit_job");
    assert_eq!(e[1]["action"], "cancel_job");
    for x in e {
        assert_eq!(x["actor"], Value::Null);
        assert_eq!(x["target"], id);
    }
    assert_eq!(page["next"], Value::Null);
    // Bad paging parameters name themselves.
    for q in ["limit=0", "limit=x", "after=-1", "after=z", "before=3"] {
        problem(s.get(&format!("/v1/audit?{q}")).await, 400).await;
    }
    s.stop().await;
}

fn retry_after(r: &Response) -> u64 {
    r.headers()["retry-after"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn over_the_rate_limit_429_with_retry_after_then_success_after_waiting() {
    let s = TestServer::start(|c| {
        c.workers = 0;
        c.api_keys = keys();
        // One a second: a refill takes long enough not to race the test's own pace.
        c.rate_limit = Some(1);
    })
    .await;
    // The burst (one submission) passes; the next is refused.
    json_of(call(&s, Some(ROBOT_A), Method::POST, "/v1/jobs").await, 202).await;
    let r = call(&s, Some(ROBOT_A), Method::POST, "/v1/jobs").await;
    let wait = retry_after(&r);
    assert!(wait >= 1, "{wait}");
    let p = problem(r, 429).await;
    assert_eq!(p["type"], "urn:ablation-planner:problem:rate-limited");
    // Reads of the same key are counted too; another key has its own bucket.
    problem(call(&s, Some(ROBOT_A), Method::GET, "/v1/jobs").await, 429).await;
    let metrics = call(&s, Some(READER), Method::GET, "/metrics").await;
    assert_eq!(metrics.status(), 200);
    let text = metrics.text().await.unwrap();
    assert!(
        text.contains("ablation_http_rate_limited_total 2\n"),
        "{text}"
    );
    // Callers without a valid key are counted per client IP: guessing is limited too.
    problem(call(&s, Some("guess"), Method::GET, "/v1/jobs").await, 401).await;
    problem(call(&s, Some("guess"), Method::GET, "/v1/jobs").await, 429).await;
    // Public routes are not limited.
    for _ in 0..5 {
        assert_eq!(s.get("/healthz").await.status(), 200);
    }
    tokio::time::sleep(Duration::from_secs(wait)).await;
    json_of(call(&s, Some(ROBOT_A), Method::POST, "/v1/jobs").await, 202).await;
    s.stop().await;
}

/// A GET of the job list as if through a proxy that says the client is `client`.
async fn forwarded(s: &TestServer, client: &str) -> u16 {
    s.client
        .get(s.url("/v1/jobs"))
        .header("x-forwarded-for", format!("{client}, 10.1.2.3"))
        .send()
        .await
        .unwrap()
        .status()
        .as_u16()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn behind_a_trusted_proxy_each_forwarded_client_has_its_own_bucket() {
    // The test's own address is the proxy, and so is 10.0.0.0/8 (its upstream hop).
    let s = TestServer::start(|c| {
        c.workers = 0;
        c.rate_limit = Some(1);
        c.trusted_proxies = vec![
            "127.0.0.1/32".parse().unwrap(),
            "10.0.0.0/8".parse().unwrap(),
        ];
    })
    .await;
    assert_eq!(forwarded(&s, "198.51.100.1").await, 200);
    assert_eq!(forwarded(&s, "198.51.100.1").await, 429);
    assert_eq!(forwarded(&s, "198.51.100.2").await, 200);
    // The audit log names the forwarded client, not the proxy.
    let r = s
        .client
        .post(s.url("/v1/jobs"))
        .header("x-forwarded-for", "198.51.100.3")
        .json(&fast_job())
        .send()
        .await
        .unwrap();
    json_of(r, 202).await;
    let audit = s.get_json("/v1/audit").await;
    assert_eq!(audit["entries"][0]["client_ip"], "198.51.100.3", "{audit}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_untrusted_peers_forwarded_header_is_ignored() {
    let s = TestServer::start(|c| {
        c.workers = 0;
        c.rate_limit = Some(1);
        c.trusted_proxies = vec!["192.0.2.0/24".parse().unwrap()];
    })
    .await;
    // Both count against the peer (127.0.0.1), whatever they claim.
    assert_eq!(forwarded(&s, "198.51.100.1").await, 200);
    assert_eq!(forwarded(&s, "198.51.100.2").await, 429);
    s.stop().await;
}

/// A body of `n` bytes as 64 KiB chunks (sent chunked: no Content-Length).
fn chunked(n: usize) -> reqwest::Body {
    let chunk = 64 << 10;
    let parts = (0..n.div_ceil(chunk))
        .map(move |i| Ok::<Vec<u8>, std::io::Error>(vec![b' '; chunk.min(n - i * chunk)]));
    reqwest::Body::wrap_stream(futures_util::stream::iter(parts))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_streamed_body_over_the_limit_reads_413_every_time() {
    let limit = 1 << 20;
    let s = TestServer::start(|c| {
        c.workers = 0;
        c.body_limit = limit;
    })
    .await;
    let big = 6 << 20;
    for i in 0..20 {
        let r = s
            .client
            .post(s.url("/v1/jobs"))
            .header("content-type", "application/json")
            .body(vec![b' '; big])
            .send()
            .await
            .unwrap_or_else(|e| panic!("round {i}, Content-Length: {e:?}"));
        problem(r, 413).await;
        let r = s
            .client
            .post(s.url("/v1/jobs"))
            .header("content-type", "application/json")
            .body(chunked(big))
            .send()
            .await
            .unwrap_or_else(|e| panic!("round {i}, chunked: {e:?}"));
        problem(r, 413).await;
    }
    // The connection the client keeps is still good.
    s.submit(&fast_job()).await;
    s.stop().await;

    // Refused before the body is read (no key): the 401 is read as well.
    let s = TestServer::start(|c| {
        c.workers = 0;
        c.body_limit = limit;
        c.api_keys = keys();
    })
    .await;
    for i in 0..5 {
        let r = s
            .client
            .post(s.url("/v1/jobs"))
            .header("content-type", "application/json")
            .body(chunked(big))
            .send()
            .await
            .unwrap_or_else(|e| panic!("round {i}: {e:?}"));
        problem(r, 401).await;
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pages_assets_and_the_api_carry_the_security_headers() {
    let dir = tempfile::tempdir().unwrap();
    let page = "<!doctype html><html><head><script src=\"/app.js\"></script>\
                <script>window.boot = 1;</script></head><body></body></html>";
    std::fs::write(dir.path().join("index.html"), page).unwrap();
    std::fs::write(dir.path().join("app.js"), "console.log('ui');").unwrap();
    let static_dir = dir.path().to_path_buf();
    let s = TestServer::start(move |c| {
        c.workers = 0;
        c.static_dir = Some(static_dir);
    })
    .await;
    let common = |r: &Response, what: &str| {
        let h = r.headers();
        assert_eq!(h["x-content-type-options"], "nosniff", "{what}");
        assert_eq!(h["referrer-policy"], "no-referrer", "{what}");
        assert_eq!(h["x-frame-options"], "DENY", "{what}");
    };
    let csp_of = |r: &Response| {
        r.headers()["content-security-policy"]
            .to_str()
            .unwrap()
            .to_string()
    };

    let r = s.get("/").await;
    common(&r, "/");
    let csp = csp_of(&r);
    let hash =
        base64::engine::general_purpose::STANDARD.encode(Sha256::digest(b"window.boot = 1;"));
    let directives: Vec<&str> = csp.split(';').map(str::trim).collect();
    for d in [
        "default-src 'self'",
        "style-src 'self' 'unsafe-inline'",
        "img-src 'self' data: blob:",
        "frame-ancestors 'none'",
        "object-src 'none'",
    ] {
        assert!(directives.contains(&d), "{d} in {csp}");
    }
    assert!(
        directives.contains(&format!("script-src 'self' 'sha256-{hash}'").as_str()),
        "the inline script is allowed by its hash only: {csp}"
    );
    assert_eq!(
        r.text().await.unwrap(),
        page,
        "the page is served unchanged"
    );

    let r = s.get("/app.js").await;
    assert_eq!(r.status(), 200);
    common(&r, "/app.js");
    assert!(csp_of(&r).starts_with("default-src 'self'; script-src 'self';"));

    for path in ["/v1/jobs", "/v1/jobs/not-a-job"] {
        let r = s.get(path).await;
        common(&r, path);
        assert_eq!(r.headers()["cache-control"], "no-store", "{path}");
    }
    // The UI built into the binary has no inline script: its pages get the policy
    // without hashes.
    let r = TestServer::start(|c| {
        c.workers = 0;
        c.static_dir = None;
    })
    .await;
    let resp = r.get("/jobs/x").await;
    let csp = csp_of(&resp);
    assert!(
        csp.starts_with("default-src 'self'; script-src 'self';") && !csp.contains("sha256-"),
        "{csp}"
    );
    r.stop().await;
    s.stop().await;
}

#[test]
fn a_malformed_keys_file_stops_the_start_naming_its_line() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("keys");
    let hex: String = Sha256::digest(b"k1")
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    std::fs::write(&file, format!("# keys\nrobot:submit:{hex}\nbroken-line\n")).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ablation-planner"))
        .args(["serve", "--bind", "127.0.0.1:0", "--api-keys-file"])
        .arg(&file)
        .arg("--data-dir")
        .arg(dir.path().join("data"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line 3"), "{err}");
}
