//! A session against the feedback job it mirrors: the same cuts for the same request, the
//! same count of observations and cuts in batches, and the tissue estimate an identifying
//! session reports in every step, kept across a restart.

#[path = "common/http.rs"]
mod http;
#[path = "common/sessions.rs"]
mod sessions;

use std::time::Duration;

use http::TestServer;
use serde_json::{json, Value};
use sessions::{advance, all_steps, create, measure, session_req};

/// One feedback step serves both: a feedback job (the receding-horizon loop) and a session
/// stepped over HTTP, for the same problem, planner, plant and seed, execute the same cuts
/// and end on the same surface, for a robot's observations and for the simulated plant.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_and_a_feedback_job_make_the_same_cuts() {
    let s = TestServer::start(|_| {}).await;
    let plant = json!({"beta": 2.845, "phi": 1.842, "noise_std": 0.01});
    for (planner, identify) in [
        (
            json!({"kind": "graph-search", "k_f": 2000, "max_cuts": 8}),
            false,
        ),
        (json!({"kind": "nonlinear-opt", "max_cuts": 8}), false),
        // The tissue estimator travels with the stored session: still the same cuts.
        (json!({"kind": "nonlinear-opt", "max_cuts": 8}), true),
    ] {
        let job = json!({"scenario": "two-cut", "planner": planner, "seed": 4,
                         "control": {"mode": "feedback", "plant": plant, "identify": identify}});
        let submitted = s.submit(&job).await;
        let id = submitted["id"].as_str().unwrap().to_string();
        let done = s.wait_finished(&id, Duration::from_secs(120)).await;
        assert_eq!(done["state"], "succeeded", "{done}");
        let result = s.get_json(&format!("/v1/jobs/{id}/result")).await;
        let job_cuts = result["cuts"].as_array().unwrap().clone();
        assert!(!job_cuts.is_empty());

        let req = json!({"scenario": "two-cut", "planner": planner, "seed": 4, "plant": plant,
                         "identify": identify});
        let sess = create(&s, &req).await;
        let sid = sess["id"].as_str().unwrap().to_string();
        let mut cuts = vec![sess["next_cut"].clone()];
        let mut last = sess.clone();
        while last["next_cut"].is_object() {
            last = advance(&s, &sid).await;
            if last["next_cut"].is_object() {
                cuts.push(last["next_cut"].clone());
            }
        }
        assert_eq!(
            cuts, job_cuts,
            "{planner}: the session's cuts are the job's"
        );
        assert_eq!(
            last["reason"], result["stats"]["stop_reason"],
            "{planner}: both stop for the same reason"
        );
    }
    s.stop().await;
}

/// A feedback job that observes every 3 cuts counts apart what it executed and what it
/// measured: `progress.cuts` and the result's cuts, `stats.observations` (one per batch,
/// the session's `observations` for the same request), `progress.round` the decisions
/// (`stats.rounds`), not the cuts.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_feedback_job_in_batches_counts_observations_and_cuts_apart() {
    let s = TestServer::start(|_| {}).await;
    let planner = json!({"kind": "graph-search", "k_f": 2000, "max_cuts": 12});
    let plant = json!({"beta": 2.85, "phi": 1.84, "noise_std": 0.01});
    let job = json!({"scenario": "square-well", "planner": planner, "seed": 3,
                     "control": {"mode": "feedback", "plant": plant, "observe_every": 3}});
    let id = s.submit(&job).await["id"].as_str().unwrap().to_string();
    let done = s.wait_finished(&id, Duration::from_secs(120)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    let result = s.get_json(&format!("/v1/jobs/{id}/result")).await;
    let (stats, p) = (&result["stats"], &done["progress"]);
    let cuts = result["cuts"].as_array().unwrap().len();
    let observations = stats["observations"].as_u64().unwrap() as usize;
    assert!(
        observations < cuts,
        "batches of more than one cut: {stats}, {cuts} cuts"
    );
    assert!(
        cuts <= 3 * observations,
        "at most 3 cuts an observation: {stats}"
    );
    assert_eq!(p["cuts"], cuts, "{p}");
    assert_eq!(
        p["round"], stats["rounds"],
        "rounds are decisions: {p} {stats}"
    );

    // The same request as a plant session: as many observations, the same cuts.
    let req = json!({"scenario": "square-well", "planner": planner, "seed": 3, "plant": plant,
                     "observe_every": 3});
    let sid = create(&s, &req).await["id"].as_str().unwrap().to_string();
    let mut last = Value::Null;
    while last["done"] != true {
        last = advance(&s, &sid).await;
    }
    let full = s.get_json(&format!("/v1/sessions/{sid}")).await;
    assert_eq!(full["observations"], observations, "{full}");
    assert_eq!(full["cuts_done"], cuts);

    // Feed-forward has no observations to count.
    let ff = json!({"scenario": "square-well", "planner": planner, "seed": 3});
    let fid = s.submit(&ff).await["id"].as_str().unwrap().to_string();
    s.wait_finished(&fid, Duration::from_secs(120)).await;
    let r = s.get_json(&format!("/v1/jobs/{fid}/result")).await;
    assert!(r["stats"].get("observations").is_none(), "{}", r["stats"]);
    s.stop().await;
}

/// A session that identifies the tissue reports, in every step and in the session, the
/// estimate it planned with and its credible box; the estimator is stored with the session,
/// so after a restart the estimate is the one before it and the steps go on learning.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn identifying_session_steps_report_the_estimate_across_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let (beta, phi) = (2.845, 1.842);
    let req = json!({"scenario": "two-cut", "seed": 2, "identify": true,
                     "planner": {"kind": "nonlinear-opt", "max_cuts": 6},
                     "plant": {"beta": beta, "phi": phi, "noise_std": 0.01}});
    let s = TestServer::start_in(dir.path(), |_| {}).await;
    let sess = create(&s, &req).await;
    let id = sess["id"].as_str().unwrap().to_string();
    // Before any cut the estimate is the prior: nominal tissue, the prior box.
    let b0 = sess["identification"]["beta"].as_f64().unwrap();
    assert!((b0 - 2.995).abs() < 1e-9, "{sess}");
    let prior_box = sess["identification"]["box"]["beta"].clone();
    let mut steps = Vec::new();
    for _ in 0..2 {
        steps.push(advance(&s, &id).await);
    }
    let before = s.get_json(&format!("/v1/sessions/{id}")).await;
    s.stop().await;

    let s = TestServer::start_in(dir.path(), |_| {}).await;
    let after = s.get_json(&format!("/v1/sessions/{id}")).await;
    assert_eq!(after["identification"], before["identification"], "{after}");
    assert_eq!(after["identification"], steps[1]["estimate"]);
    while steps.last().unwrap()["next_cut"].is_object() && steps.len() < 5 {
        steps.push(advance(&s, &id).await);
    }
    // Each step's box holds its estimate (whether it holds the truth is statistical: the
    // 40-seed test in tests/adaptive.rs), and the estimate has moved towards the plant.
    for st in &steps {
        let e = &st["estimate"];
        let b = &e["box"];
        assert!(e["beta_sd"].as_f64().unwrap() > 0.0, "{st}");
        for k in ["beta", "phi"] {
            let v = e[k].as_f64().unwrap();
            let (lo, hi) = (b[k][0].as_f64().unwrap(), b[k][1].as_f64().unwrap());
            assert!(lo <= v && v <= hi, "step {}: {e}", st["step"]);
        }
    }
    let end = &steps.last().unwrap()["estimate"];
    assert!(
        (end["beta"].as_f64().unwrap() - beta).abs() < (2.995 - beta),
        "{end}"
    );
    assert!(
        (end["phi"].as_f64().unwrap() - phi).abs() < (1.939 - phi),
        "{end}"
    );
    // The box has shrunk from the prior's, and the session shows the last step's estimate.
    let last = steps.last().unwrap();
    let width = |b: &Value| b[1].as_f64().unwrap() - b[0].as_f64().unwrap();
    assert!(
        width(&last["estimate"]["box"]["beta"]) < width(&prior_box) / 2.0,
        "{last}"
    );
    let now = s.get_json(&format!("/v1/sessions/{id}")).await;
    assert_eq!(now["identification"], last["estimate"]);
    let stored = all_steps(&s, &id, 2).await;
    assert_eq!(stored.len(), steps.len());
    assert_eq!(stored.last().unwrap()["estimate"], last["estimate"]);

    // Without identification (`identify: false`; sessions identify by default) a step's
    // estimate is null.
    let mut plain_req = session_req();
    plain_req["identify"] = json!(false);
    let plain = create(&s, &plain_req).await;
    assert!(plain["identification"].is_null(), "{plain}");
    let pid = plain["id"].as_str().unwrap().to_string();
    let cut = plain["next_cut"].clone();
    let step: Value = s
        .post(
            &format!("/v1/sessions/{pid}/observations"),
            &json!({"points": measure(&s, &[cut]).await}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert!(step.get("estimate").is_some_and(Value::is_null), "{step}");
    s.stop().await;
}
