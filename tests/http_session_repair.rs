//! Sessions that repair their plans, over HTTP: many robots stepping at once lose and
//! double no step (each step is recorded only if the session still has the cut count it
//! started from), each step says how it re-planned, and `/metrics` shows the step times.

#[path = "common/http.rs"]
mod http;

use std::collections::BTreeSet;

use http::TestServer;
use serde_json::{json, Value};

fn plant_session(seed: u64) -> Value {
    json!({"scenario": "square-well",
        "planner": {"kind": "graph-search", "k_f": 1000, "max_cuts": 6},
        "plant": {"beta": 2.995 * 0.95, "phi": 1.939 * 0.95, "noise_std": 0.01},
        "seed": seed})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn many_sessions_step_at_once_without_a_lost_or_doubled_step() {
    let s = TestServer::start(|c| c.workers = 2).await;
    let mut ids = Vec::new();
    for seed in 1..=4 {
        let r = s.post("/v1/sessions", &plant_session(seed)).await;
        assert_eq!(r.status(), 201);
        let v: Value = r.json().await.unwrap();
        ids.push(v["id"].as_str().unwrap().to_string());
    }
    // Three rounds; in each, every session gets two advances at once.
    let mut answered: Vec<Vec<u64>> = vec![Vec::new(); ids.len()];
    for _ in 0..3 {
        let mut tasks = Vec::new();
        for (k, id) in ids.iter().enumerate() {
            for _ in 0..2 {
                let (client, url) = (
                    s.client.clone(),
                    s.url(&format!("/v1/sessions/{id}/advance")),
                );
                tasks.push(tokio::spawn(async move {
                    let r = client.post(url).json(&json!({})).send().await.unwrap();
                    let status = r.status().as_u16();
                    (k, status, r.json::<Value>().await.unwrap())
                }));
            }
        }
        for t in tasks {
            let (k, status, v) = t.await.unwrap();
            match status {
                200 => {
                    let how = v["replanned"].as_str().unwrap_or("none");
                    assert!(
                        ["repair", "full"].contains(&how) || v["done"] == true,
                        "{v}"
                    );
                    answered[k].push(v["step"].as_u64().unwrap());
                }
                // The other request of the pair lost the race, or the session is done.
                409 => {}
                other => panic!("advance: {other}: {v}"),
            }
        }
    }
    for (k, id) in ids.iter().enumerate() {
        let page = s
            .get_json(&format!("/v1/sessions/{id}/steps?limit=100"))
            .await;
        let steps: Vec<u64> = page["items"]
            .as_array()
            .unwrap()
            .iter()
            .map(|i| i["step"].as_u64().unwrap())
            .collect();
        let n = steps.len() as u64;
        assert!(n >= 1, "every session stepped");
        assert_eq!(
            steps,
            (1..=n).collect::<Vec<_>>(),
            "no step lost or doubled"
        );
        let unique: BTreeSet<u64> = answered[k].iter().copied().collect();
        assert_eq!(unique.len(), answered[k].len(), "no step answered twice");
        assert_eq!(
            unique,
            steps.iter().copied().collect(),
            "every answer recorded"
        );
        let sess = s.get_json(&format!("/v1/sessions/{id}")).await;
        assert_eq!(sess["cuts_done"].as_u64(), Some(n));
    }
    let m = s.client.get(s.url("/metrics")).send().await.unwrap();
    let text = m.text().await.unwrap();
    assert!(
        text.contains("ablation_session_step_seconds_bucket{le=\"+Inf\",planner=\"graph-search\"}"),
        "{text}"
    );
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_replan_is_422_naming_the_field() {
    let s = TestServer::start(|_| {}).await;
    let mut req = plant_session(1);
    req["replan"] = json!("later");
    let r = s.post("/v1/sessions", &req).await;
    assert_eq!(r.status(), 422);
    let v: Value = r.json().await.unwrap();
    assert!(v.to_string().contains("replan"), "{v}");
    s.stop().await;
}
