//! Helpers of the session tests (tests/http_sessions.rs, tests/http_session_feedback.rs):
//! creating, advancing and reading a session over HTTP. Included after `mod http;` with
//! `#[path = "common/sessions.rs"] mod sessions;`.
#![allow(dead_code)]

use serde_json::{json, Value};

use super::http::TestServer;

pub fn session_req() -> Value {
    json!({"scenario": "square-well", "planner": {"kind": "graph-search", "k_f": 2000, "max_cuts": 12}, "seed": 3})
}

pub async fn create(s: &TestServer, req: &Value) -> Value {
    let r = s.post("/v1/sessions", req).await;
    assert_eq!(r.status(), 201, "{}", r.text().await.unwrap());
    let loc = r.headers()["location"].to_str().unwrap().to_string();
    let v: Value = r.json().await.unwrap();
    assert_eq!(loc, format!("/v1/sessions/{}", v["id"].as_str().unwrap()));
    v
}

/// Executes a plant session's pending cuts (`/advance`): the step's answer (200).
pub async fn advance(s: &TestServer, id: &str) -> Value {
    let r = s
        .post(&format!("/v1/sessions/{id}/advance"), &json!({}))
        .await;
    assert_eq!(r.status(), 200);
    r.json().await.unwrap()
}

/// What the robot measures after `cuts`: the forward model through `/v1/simulate`.
pub async fn measure(s: &TestServer, cuts: &[Value]) -> Vec<Value> {
    let r = s
        .post(
            "/v1/simulate",
            &json!({"scenario": "square-well", "cuts": cuts}),
        )
        .await;
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    v["points"].as_array().unwrap().clone()
}

/// Every step of a session, read page by page (`limit` per page) through the `next` links.
pub async fn all_steps(s: &TestServer, id: &str, limit: usize) -> Vec<Value> {
    let mut url = format!("/v1/sessions/{id}/steps?limit={limit}");
    let mut out = Vec::new();
    loop {
        let page = s.get_json(&url).await;
        let items = page["items"].as_array().unwrap();
        assert!(items.len() <= limit, "{page}");
        out.extend(items.iter().cloned());
        match page["next"].as_str() {
            Some(next) => {
                assert_eq!(items.len(), limit, "only a full page has a next: {page}");
                url = next.to_string();
            }
            None => return out,
        }
    }
}
