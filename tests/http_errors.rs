//! Every class of bad input is a 4xx with `application/problem+json`; validation errors name
//! each bad field. The rules are those of the model (README "The problem format").

#[path = "common/bad_problems.rs"]
mod bad_problems;
#[path = "common/http.rs"]
mod http;

use bad_problems::good_problem;
use futures_util::stream;
use http::{fields, problem, TestServer};
use serde_json::{json, Value};

fn job(p: Value) -> Value {
    json!({"problem": p, "planner": {"kind": "graph-search", "k_f": 100, "max_rounds": 1}})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_model_validation_rule_is_422_naming_the_field_on_every_route() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let cases = bad_problems::cases();
    for (what, edit, field) in cases {
        let mut p = good_problem();
        edit(&mut p);
        for (route, body) in [
            ("/v1/jobs", job(p.clone())),
            ("/v1/simulate", json!({"problem": p.clone(), "cuts": []})),
            (
                "/v1/sessions",
                json!({"problem": p.clone(), "planner": {"kind": "graph-search", "k_f": 100}}),
            ),
        ] {
            let v = problem(s.post(route, &body).await, 422).await;
            assert!(
                fields(&v).iter().any(|f| f.starts_with(field)),
                "{what} on {route}: no field {field} in {v}"
            );
            assert!(v["type"].as_str().unwrap().ends_with("validation"), "{v}");
        }
    }
    // Nothing was queued.
    assert!(s.get_json("/v1/jobs").await["items"]
        .as_array()
        .unwrap()
        .is_empty());
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn job_shape_errors_are_422_naming_the_field() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let cases = [
        (json!({"scenario": "nope"}), "scenario"),
        (
            json!({"scenario": "square-well", "problem": good_problem()}),
            "scenario",
        ),
        (json!({"planner": {"kind": "graph-search"}}), "problem"),
        (
            json!({"scenario": "square-well", "planner": {"kind": "magic"}}),
            "planner",
        ),
        (
            json!({"scenario": "square-well", "planner": {"kind": "graph-search", "kf": 10}}),
            "planner",
        ),
        (
            json!({"scenario": "square-well", "planner": {"kind": "graph-search", "k_f": 0}}),
            "planner.k_f",
        ),
        (
            json!({"scenario": "square-well", "planner": {"kind": "graph-search", "lambda": 0.5}}),
            "planner.lambda",
        ),
        (
            json!({"scenario": "square-well", "planner": {"kind": "graph-search", "k_f": "many"}}),
            "planner.k_f",
        ),
        (
            json!({"scenario": "square-well", "control": {"mode": "sideways"}}),
            "control.mode",
        ),
        (
            json!({"scenario": "square-well", "control": {"plant": {"beta": 0.0, "phi": 1.0}}}),
            "control.plant.beta",
        ),
        (json!({"scenario": "square-well", "seed": -1}), "seed"),
        (json!({"scenario": "square-well", "seed": 1.5}), "seed"),
        (json!({"scenario": "square-well", "colour": "red"}), ""),
        (json!([1, 2, 3]), ""),
        (json!("a job"), ""),
    ];
    for (body, field) in cases {
        let v = problem(s.post("/v1/jobs", &body).await, 422).await;
        assert!(
            fields(&v).iter().any(|f| f.starts_with(field)),
            "{body}: no {field:?} in {v}"
        );
    }
    // Simulate: the cuts.
    let v = problem(
        s.post(
            "/v1/simulate",
            &json!({"scenario": "square-well", "cuts": [{"x": 0.0, "power": -1.0}]}),
        )
        .await,
        422,
    )
    .await;
    assert!(fields(&v).contains(&"cuts[0].power".to_string()), "{v}");
    let v = problem(
        s.post(
            "/v1/simulate",
            &json!({"scenario": "square-well", "cuts": [{"x": 0.0, "power": 5.0}], "lambda": 0.1}),
        )
        .await,
        422,
    )
    .await;
    assert!(fields(&v).contains(&"lambda".to_string()), "{v}");
    let v = problem(
        s.post("/v1/simulate", &json!({"scenario": "square-well"}))
            .await,
        422,
    )
    .await;
    assert!(v["detail"].as_str().unwrap().contains("cuts"), "{v}");
    let many = vec![json!({"x": 0.0, "power": 5.0}); 60_000];
    let v = problem(
        s.post(
            "/v1/simulate",
            &json!({"scenario": "tumor-3d", "cuts": many}),
        )
        .await,
        422,
    )
    .await;
    assert!(fields(&v).contains(&"cuts".to_string()), "{v}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn non_finite_numbers_malformed_json_and_huge_grids() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let post_raw = |body: String| {
        s.client
            .post(s.url("/v1/jobs"))
            .header("content-type", "application/json")
            .body(body)
            .send()
    };
    // 1e999 is not a finite number: 422 naming the field (keys are sorted, so the first
    // -1.5 replaced is constraint[1]).
    let text = job(good_problem())
        .to_string()
        .replacen("-1.5", "-1e999", 1);
    let v = problem(post_raw(text).await.unwrap(), 422).await;
    assert!(
        fields(&v).contains(&"problem.constraint[1]".to_string()),
        "{v}"
    );
    // Not JSON at all: 400.
    for bad in [
        "{\"scenario\": ",
        "{scenario: 1}",
        "{\"a\": 1} trailing",
        "",
        "   ",
    ] {
        let v = problem(post_raw(bad.into()).await.unwrap(), 400).await;
        assert!(
            v["type"].as_str().unwrap().ends_with("malformed-request"),
            "{bad:?}: {v}"
        );
    }
    // More than 1,000,000 points.
    let x: Vec<f64> = (0..1001).map(|i| i as f64).collect();
    let big = json!({"problem": {"grid": {"x": x, "y": x}, "objective": [], "tissue": {"beta": 1.0, "phi": 1.0}}});
    let v = problem(s.post("/v1/jobs", &big).await, 422).await;
    assert!(fields(&v).contains(&"problem.grid".to_string()), "{v}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_content_type_is_415_and_a_big_body_is_413() {
    let s = TestServer::start(|c| {
        c.workers = 0;
        c.body_limit = 4096;
    })
    .await;
    let body = json!({"scenario": "square-well"}).to_string();
    for ct in [
        None,
        Some("text/plain"),
        Some("application/x-www-form-urlencoded"),
    ] {
        let mut rq = s.client.post(s.url("/v1/jobs")).body(body.clone());
        if let Some(ct) = ct {
            rq = rq.header("content-type", ct);
        }
        problem(rq.send().await.unwrap(), 415).await;
    }
    // application/json with parameters and +json are fine.
    for ct in [
        "application/json; charset=utf-8",
        "application/vnd.ablation+json",
    ] {
        let r = s
            .client
            .post(s.url("/v1/jobs"))
            .header("content-type", ct)
            .body(body.clone())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 202, "{ct}");
    }
    // Too large with a Content-Length, and streamed (chunked) past the limit.
    let big = job(json!({"grid": {"x": (0..2000).map(|i| i as f64).collect::<Vec<_>>()}}));
    let r = s.post("/v1/jobs", &big).await;
    let v = problem(r, 413).await;
    assert!(
        v["type"].as_str().unwrap().ends_with("body-too-large"),
        "{v}"
    );
    // The server answers 413 and closes while the client may still be writing; the client
    // then sometimes sees a broken pipe instead of the answer. Try again (at most 5 times)
    // until the 413 itself is read.
    let mut seen = false;
    for _ in 0..5 {
        let chunks: Vec<Result<String, std::io::Error>> = (0..100)
            .map(|_| Ok("[0.0, 1.0, 2.0, 3.0],".repeat(10)))
            .collect();
        let sent = s
            .client
            .post(s.url("/v1/simulate"))
            .header("content-type", "application/json")
            .body(reqwest::Body::wrap_stream(stream::iter(chunks)))
            .send()
            .await;
        match sent {
            Ok(r) => {
                problem(r, 413).await;
                seen = true;
                break;
            }
            Err(e) if e.is_request() => continue,
            Err(e) => panic!("{e}"),
        }
    }
    assert!(seen, "a streamed body past the limit never got its 413");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_ids_routes_and_methods_are_problems_too() {
    let s = TestServer::start(|c| c.workers = 0).await;
    for path in [
        "/v1/jobs/9a0c8d8e-4f4b-4a55-8a3e-5b1f6a9f0c11",
        "/v1/jobs/not-a-uuid",
        "/v1/jobs/9a0c8d8e-4f4b-4a55-8a3e-5b1f6a9f0c11/result",
        "/v1/sessions/9a0c8d8e-4f4b-4a55-8a3e-5b1f6a9f0c11",
        "/v1/scenarios/atlantis",
        "/v1/nothing-here",
        "/nothing-here.html",
    ] {
        problem(s.get(path).await, 404).await;
    }
    let r = s.client.put(s.url("/v1/jobs")).send().await.unwrap();
    assert!(r.headers().contains_key("allow"));
    problem(r, 405).await;
    let r = s
        .client
        .post(s.url("/v1/jobs"))
        .header("content-type", "application/json")
        .header("idempotency-key", "x".repeat(300))
        .body("{}")
        .send()
        .await
        .unwrap();
    problem(r, 400).await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn numbers_beyond_1e9_are_refused_naming_the_field_but_seeds_are_not() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let body = json!({"scenario": "square-well", "cuts": [{"x": 0.0, "power": 8.9e307}]});
    let v = problem(s.post("/v1/simulate", &body).await, 422).await;
    assert_eq!(fields(&v), ["cuts[0].power"]);
    let mut p = good_problem();
    p["objective"][2] = json!(-5e12);
    let v = problem(s.post("/v1/jobs", &job(p)).await, 422).await;
    assert_eq!(fields(&v), ["problem.objective[2]"]);
    let mut ok = http::fast_job();
    ok["seed"] = json!(u64::MAX);
    s.submit(&ok).await;
    s.stop().await;
}
