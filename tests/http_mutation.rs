//! The HTTP mutation test: valid requests to every POST route, mutated
//! from a fixed seed (fields removed and added, wrong types, huge and tiny numbers,
//! NaN-like and long strings, deep nesting, byte flips of the JSON text and of uploaded
//! files), several hundred in all. Every answer is a success or a 4xx problem+json that
//! says what is wrong (a 422 names each refused field), and the server still answers
//! /healthz at the end (and every 50 requests on the way).

#[path = "common/http.rs"]
mod http;
#[path = "common/mutate.rs"]
mod mutate;

use std::collections::BTreeMap;
use std::time::Duration;

use http::TestServer;
use mutate::{mutate_bytes, mutate_json};
use reqwest::multipart::{Form, Part};
use serde_json::{json, Value};

const SEED: u64 = 0x1457_2026;
/// Mutated requests per route (JSON routes get as many again as byte flips).
const PER_ROUTE: u64 = 60;

fn job() -> Value {
    json!({"scenario": "square-well", "seed": 3, "deadline_s": 5,
        "planner": {"kind": "graph-search", "k_f": 500, "max_rounds": 2, "eps_c": 0.001},
        "control": {"mode": "feedback", "plant": {"beta": 2.9, "phi": 1.9, "noise_std": 0.01}}})
}

fn session() -> Value {
    json!({"scenario": "square-well", "seed": 4,
        "planner": {"kind": "nonlinear-opt", "max_cuts": 50},
        "identify": true, "uncertainty": 0.2})
}

fn simulate() -> Value {
    json!({"scenario": "two-cut", "lambda": 2.0,
        "cuts": [{"x": 0.1, "power": 3.0, "theta_x": 0.1}, {"x": -0.2, "power": 1.0}]})
}

fn observation() -> Value {
    json!({"heights": vec![0.0; 100], "step": 1})
}

fn import_options() -> Value {
    json!({
        "frame": {"origin": [10.0, -20.0, 41.0], "u": [1.0, 0.0, 0.0], "v": [0.0, 1.0, 0.0]},
        "grid": {"x": [-4.0, -2.0, 0.0, 2.0, 4.0], "y": [-4.0, -2.0, 0.0, 2.0, 4.0]},
        "target": [1], "avoid": [2],
    })
}

/// Answers seen: (route, status) -> count.
#[derive(Default)]
struct Tally(BTreeMap<(String, u16), usize>);

impl Tally {
    /// Records an answer, asserting that it is no 5xx and that an error is problem+json.
    async fn check(&mut self, route: &str, what: &str, r: reqwest::Response) {
        let status = r.status().as_u16();
        let ct = r
            .headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string();
        let text = r.text().await.unwrap_or_default();
        assert!(status < 500, "{route} answered {status} to {what}: {text}");
        assert!(
            (200..300).contains(&status) || (400..500).contains(&status),
            "{route} answered {status} to {what}: {text}"
        );
        if status >= 400 {
            assert!(
                ct.starts_with("application/problem+json"),
                "{route} {status} is not problem+json ({ct}) for {what}: {text}"
            );
            let p: Value = serde_json::from_str(&text)
                .unwrap_or_else(|e| panic!("{route} {status}: the body is not JSON ({e}): {text}"));
            assert_eq!(p["status"], status, "{route} for {what}: {text}");
            assert!(
                p["detail"].as_str().is_some_and(|d| !d.is_empty()),
                "{route} {status} says nothing for {what}: {text}"
            );
            // A refused value names its field (syntax errors, 400, name a position instead).
            if status == 422 {
                let errors = p["errors"].as_array().cloned().unwrap_or_default();
                assert!(
                    !errors.is_empty()
                        && errors.iter().all(|e| e["field"].is_string()
                            && e["message"].as_str().is_some_and(|m| !m.is_empty())),
                    "{route} 422 names no field for {what}: {text}"
                );
            }
        }
        *self.0.entry((route.to_string(), status)).or_default() += 1;
    }

    fn total(&self) -> usize {
        self.0.values().sum()
    }
}

async fn post_raw(s: &TestServer, path: &str, body: Vec<u8>) -> reqwest::Response {
    s.client
        .post(s.url(path))
        .header("content-type", "application/json")
        .body(body)
        .send()
        .await
        .unwrap()
}

async fn alive(s: &TestServer) {
    let r = s.get("/healthz").await;
    assert_eq!(r.status(), 200, "the server stopped answering");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutated_requests_get_no_5xx_and_the_server_lives() {
    let s = TestServer::start(|c| {
        c.workers = 1;
        c.limits.max_job = Duration::from_millis(500);
        c.limits.max_step = Duration::from_millis(300);
    })
    .await;
    // A robot's session and a plant session to post observations and advances to.
    let robot = s.post("/v1/sessions", &session()).await;
    assert_eq!(robot.status(), 201);
    let robot = robot.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let plant = json!({"scenario": "square-well", "seed": 5,
        "planner": {"kind": "graph-search", "k_f": 300, "max_cuts": 200},
        "plant": {"beta": 2.9, "phi": 1.9}});
    let plant = s.post("/v1/sessions", &plant).await;
    assert_eq!(plant.status(), 201);
    let plant = plant.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();

    let routes: Vec<(String, Value)> = vec![
        ("/v1/jobs".into(), job()),
        ("/v1/sessions".into(), session()),
        ("/v1/simulate".into(), simulate()),
        (format!("/v1/sessions/{robot}/observations"), observation()),
        (format!("/v1/sessions/{plant}/advance"), json!({})),
    ];
    let mut tally = Tally::default();
    let mut n = 0u64;
    for (path, base) in &routes {
        for i in 0..PER_ROUTE {
            let seed = SEED ^ (n << 20) ^ i;
            // A mutated value, then a byte-mutated text of the valid one.
            let v = mutate_json(base, seed);
            let r = s.post(path, &v).await;
            tally.check(path, &v.to_string(), r).await;
            let text = serde_json::to_vec(base).unwrap();
            let bytes = mutate_bytes(&text, seed);
            let what = String::from_utf8_lossy(&bytes).to_string();
            tally
                .check(path, &what, post_raw(&s, path, bytes).await)
                .await;
            n += 1;
            if n.is_multiple_of(25) {
                alive(&s).await;
            }
        }
    }
    // Deep nesting and long bodies, as raw text.
    for depth in [64usize, 127, 128, 129, 5000, 100_000] {
        let body = format!("{}{}", "[".repeat(depth), "]".repeat(depth)).into_bytes();
        tally
            .check(
                "/v1/jobs",
                "deep array",
                post_raw(&s, "/v1/jobs", body).await,
            )
            .await;
        let body = format!("{}1{}", "{\"a\":".repeat(depth), "}".repeat(depth)).into_bytes();
        tally
            .check(
                "/v1/sessions",
                "deep object",
                post_raw(&s, "/v1/sessions", body).await,
            )
            .await;
    }
    // Imports: mutated options, mutated files (the file's bytes and its decompressed
    // header), missing and repeated parts.
    let file = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/imaging/ras_iso.nii.gz"
    ))
    .unwrap();
    for i in 0..PER_ROUTE {
        let seed = SEED ^ 0xabcd ^ i;
        let opts = if i % 2 == 0 {
            mutate_json(&import_options(), seed).to_string()
        } else {
            import_options().to_string()
        };
        let bytes = if i % 2 == 1 {
            mutate_bytes(&file, seed)
        } else {
            file.clone()
        };
        let mut form = Form::new();
        if i % 7 != 3 {
            form = form.part("file", Part::bytes(bytes).file_name("x.nii.gz"));
        }
        if i % 11 != 5 {
            form = form.text("options", opts);
        }
        if i % 13 == 0 {
            form = form.text("options", "{}");
        }
        let r = s
            .client
            .post(s.url("/v1/imports"))
            .multipart(form)
            .send()
            .await
            .unwrap();
        tally.check("/v1/imports", "mutated import", r).await;
    }
    alive(&s).await;
    assert!(tally.total() >= 600, "{} requests", tally.total());
    for ((route, status), count) in &tally.0 {
        eprintln!("{route:<48} {status} x {count}");
    }
    // Some mutations still parse: not every answer is a refusal.
    assert!(
        tally.0.keys().any(|(_, st)| *st < 300),
        "nothing was accepted"
    );
    s.stop().await;
}
