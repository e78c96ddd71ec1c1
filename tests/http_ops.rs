//! The API key, health and readiness, metrics, the page, CORS, compression, scenarios.

#[path = "common/http.rs"]
mod http;

use std::time::Duration;

use http::{fast_job, problem, TestServer};
use serde_json::Value;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_api_key_guards_everything_but_health_the_spec_and_the_page() {
    let s = TestServer::start(|c| {
        c.workers = 0;
        c.api_key = Some("s3cret".into());
    })
    .await;
    for path in [
        "/v1/jobs",
        "/v1/scenarios",
        "/metrics",
        "/v1/jobs/9a0c8d8e-4f4b-4a55-8a3e-5b1f6a9f0c11",
    ] {
        let r = s.get(path).await;
        assert_eq!(
            r.headers()["www-authenticate"],
            "Bearer realm=\"ablation-planner\""
        );
        problem(r, 401).await;
        let r = s
            .client
            .get(s.url(path))
            .header("authorization", "Bearer wrong")
            .send()
            .await
            .unwrap();
        problem(r, 401).await;
        let r = s
            .client
            .get(s.url(path))
            .header("authorization", "s3cret")
            .send()
            .await
            .unwrap();
        problem(r, 401).await;
    }
    // A POST without the key is refused before its body is looked at.
    problem(s.post("/v1/jobs", &fast_job()).await, 401).await;
    for (path, auth) in [
        ("/v1/scenarios", "Bearer s3cret"),
        ("/metrics", "bearer s3cret"),
    ] {
        let r = s
            .client
            .get(s.url(path))
            .header("authorization", auth)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{path}");
    }
    let r = s
        .client
        .post(s.url("/v1/jobs"))
        .bearer_auth("s3cret")
        .json(&fast_job())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    for path in ["/healthz", "/readyz", "/openapi.yaml", "/"] {
        assert_eq!(s.get(path).await.status(), 200, "{path} stays open");
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_readiness_and_prometheus_metrics() {
    let s = TestServer::start(|c| c.workers = 1).await;
    assert_eq!(s.get_json("/healthz").await["status"], "ok");
    let ready = s.get_json("/readyz").await;
    assert_eq!(ready["status"], "ready");
    assert_eq!(ready["workers"], 1);
    let id = s.submit(&fast_job()).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    s.wait_finished(&id, Duration::from_secs(60)).await;
    s.get(&format!("/v1/jobs/{id}")).await;
    s.get("/v1/jobs/nope").await;
    let r = s.get("/metrics").await;
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("application/openmetrics-text"));
    let text = r.text().await.unwrap();
    for needle in [
        "ablation_jobs{state=\"succeeded\"} 1",
        "ablation_jobs{state=\"queued\"} 0",
        "ablation_queue_depth 0",
        "ablation_workers 1",
        "# TYPE ablation_job_duration_seconds histogram",
        "ablation_job_duration_seconds_count{state=\"succeeded\"} 1",
        "ablation_job_duration_seconds_bucket{le=\"+Inf\",state=\"succeeded\"} 1",
        "ablation_http_requests_total{method=\"POST\",route=\"/v1/jobs\",status=\"202\"} 1",
        "ablation_http_requests_total{method=\"GET\",route=\"/v1/jobs/{id}\",status=\"404\"} 1",
        "# TYPE ablation_http_request_duration_seconds histogram",
    ] {
        assert!(text.contains(needle), "metrics lack {needle:?}:\n{text}");
    }
    // Every sample line is `name{labels} value` with a number.
    for line in text.lines().filter(|l| !l.starts_with('#')) {
        let value = line.rsplit(' ').next().unwrap();
        assert!(value.parse::<f64>().is_ok(), "bad sample {line:?}");
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_the_spec_scenarios_and_compression() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let r = s.get("/").await;
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/html"));
    let html = r.text().await.unwrap();
    // The UI's shell: the app module and the element it renders into.
    assert!(html.contains(r#"src="/js/app.js""#) && html.contains(r#"id="main""#));
    let r = s.get("/openapi.yaml").await;
    assert_eq!(r.headers()["content-type"], "application/yaml");
    assert!(r.text().await.unwrap().starts_with("openapi: 3.1"));
    // Scenarios.
    let list = s.get_json("/v1/scenarios").await;
    let names: Vec<&str> = list["scenarios"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["square-well", "sawtooth", "two-cut", "tumor-3d"]);
    let p = s.get_json("/v1/scenarios/square-well").await;
    assert_eq!(p["grid"]["x"].as_array().unwrap().len(), 100);
    // The problem of a scenario is a valid job problem.
    let mut job = fast_job();
    job.as_object_mut().unwrap().remove("scenario");
    job["problem"] = p;
    s.submit(&job).await;
    // Gzip when asked for (a 3-D problem is large).
    let r = s
        .client
        .get(s.url("/v1/scenarios/tumor-3d"))
        .header("accept-encoding", "gzip")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-encoding"], "gzip");
    let plain = s.get("/v1/scenarios/tumor-3d").await;
    assert!(plain.headers().get("content-encoding").is_none());
    let v: Value = plain.json().await.unwrap();
    assert_eq!(v["grid"]["y"].as_array().unwrap().len(), 100);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cors_only_for_the_configured_origins() {
    let s = TestServer::start(|c| {
        c.workers = 0;
        c.cors_origins = vec!["https://planner.example".into()];
        c.api_key = Some("k".into());
    })
    .await;
    // A preflight is answered without the key.
    let r = s
        .client
        .request(reqwest::Method::OPTIONS, s.url("/v1/jobs"))
        .header("origin", "https://planner.example")
        .header("access-control-request-method", "POST")
        .header(
            "access-control-request-headers",
            "authorization, content-type",
        )
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success(), "{}", r.status());
    assert_eq!(
        r.headers()["access-control-allow-origin"],
        "https://planner.example"
    );
    let r = s
        .client
        .get(s.url("/healthz"))
        .header("origin", "https://evil.example")
        .send()
        .await
        .unwrap();
    assert!(r.headers().get("access-control-allow-origin").is_none());
    s.stop().await;
    // None configured: no CORS headers at all.
    let s = TestServer::start(|c| c.workers = 0).await;
    let r = s
        .client
        .get(s.url("/healthz"))
        .header("origin", "https://planner.example")
        .send()
        .await
        .unwrap();
    assert!(r.headers().get("access-control-allow-origin").is_none());
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_process_cannot_open_the_same_data_directory() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let cfg = ablation_planner::service::Config::new(&s.data_dir);
    let err = ablation_planner::service::serve(listener, cfg, async {})
        .await
        .unwrap_err();
    assert!(err.to_string().contains("in use"), "{err}");
    s.stop().await;
}
