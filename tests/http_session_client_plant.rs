//! A session driven by an outside client over HTTP (SPEC 5.6): the service has no plant; the
//! client fires each answered cut on its own tissue, which the model does not describe (a
//! spot off the laser's, a sensor with outliers and dropouts), and posts the height map its
//! sensor returns, `null` where it saw nothing. With both planners, the session must end
//! done, report its model check on every step, and leave no point of the client's true
//! surface below the floor.

#[path = "common/http.rs"]
mod http;

use ablation_planner::control::sensor::Observation;
use ablation_planner::control::{Plant, PlantSpec};
use ablation_planner::metrics;
use ablation_planner::model::problem::from_value;
use ablation_planner::model::{Cut, Problem};
use http::TestServer;
use serde_json::{json, Value};

/// The client's tissue: beta -5 %, phi +3 %, the spot 10 % tighter than the laser's, noise
/// 0.01 mm, 1 % of heights off by 0.5 mm, 10 % of heights missing.
fn client_plant(problem: &Problem, seed: u64) -> Plant {
    let t = problem.tissue;
    let spec: PlantSpec = from_value(json!({
        "beta": 0.95 * t.beta, "phi": 1.03 * t.phi, "w": 0.9 * problem.laser.w,
        "noise_std": 0.01, "outlier_rate": 0.01, "outlier_mm": 0.5, "dropout": 0.1
    }))
    .expect("a plant");
    spec.resolve(problem, seed).expect("a valid plant")
}

/// The planner JSON of a case: small budgets, so that the test runs in seconds.
fn planner(kind: &str) -> Value {
    match kind {
        "graph-search" => json!({"kind": kind, "k_f": 1500, "max_cuts": 25}),
        _ => json!({"kind": kind, "max_cuts": 25}),
    }
}

fn cut_of(v: &Value) -> Cut {
    serde_json::from_value(v.clone()).expect("a cut")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_with_an_out_of_class_tissue_and_a_gappy_sensor_ends_safe() {
    let s = TestServer::start(|_| {}).await;
    let problem: Problem = ablation_planner::scenario::problem("two-cut")
        .and_then(|p| p.validate().ok())
        .expect("a scenario");
    for (kind, seed) in [("nonlinear-opt", 1u64), ("graph-search", 2)] {
        let plant = client_plant(&problem, seed);
        let req = json!({"scenario": "two-cut", "planner": planner(kind), "seed": seed,
            "noise_std": 0.01});
        let r = s.post("/v1/sessions", &req).await;
        assert_eq!(r.status(), 201, "{kind}: {}", r.text().await.unwrap());
        let sess: Value = r.json().await.unwrap();
        let id = sess["id"].as_str().unwrap().to_string();
        let mut pending: Vec<Value> = vec![sess["next_cut"].clone()];
        let mut truth = problem.initial_surface();
        let (mut fired, mut nulls, mut last) = (0usize, 0usize, Value::Null);
        for step in 1..=60 {
            for c in &pending {
                truth = plant.execute(&truth, &cut_of(c), fired);
                fired += 1;
            }
            let Observation::Heights(h) = plant.observe(&truth, step) else {
                panic!("a sensor with dropouts gives heights");
            };
            nulls += h.iter().filter(|z| z.is_none()).count();
            let body = json!({"heights": h, "step": step});
            let r = s
                .post(&format!("/v1/sessions/{id}/observations"), &body)
                .await;
            assert_eq!(r.status(), 200, "{kind} step {step}");
            last = r.json().await.unwrap();
            assert_eq!(last["step"], step, "{last}");
            let check = &last["model_check"];
            assert!(
                matches!(check["status"].as_str(), Some("consistent" | "mismatch")),
                "{kind} step {step}: {last}"
            );
            assert!(check["statistic"].is_number(), "{check}");
            if last["done"] == true {
                break;
            }
            pending = match last["next_cuts"].as_array() {
                Some(b) if !b.is_empty() => b.clone(),
                _ => vec![last["next_cut"].clone()],
            };
        }
        assert_eq!(last["done"], true, "{kind}: ends within its budget: {last}");
        assert!(nulls > 0, "the sensor dropped heights");
        // The spot the estimator ended with is the client's, within 5 %.
        let w = last["estimate"]["shape"]["w"]
            .as_f64()
            .expect("a shape estimate");
        let true_w = 0.9 * problem.laser.w;
        assert!(
            (w - true_w).abs() <= 0.05 * true_w,
            "{kind}: w {w}, true {true_w}"
        );
        // The laser's own spot is wrong, and the check says so, whether or not the spot
        // found in its place explains the residuals.
        let check = &last["model_check"];
        assert_eq!(check["status"], "mismatch", "{kind}: {check}");
        assert!(
            matches!(check["cause"].as_str(), Some("shape" | "residuals")),
            "{check}"
        );
        assert!(
            check["since_step"].as_u64().is_some_and(|k| k <= 10),
            "{check}"
        );
        let m = metrics::evaluate(&problem, &problem.initial_surface(), &truth, 2.0);
        assert_eq!(
            m.violating_points, 0,
            "{kind}: the client's true surface keeps the floor (mse {:.3e})",
            m.mse
        );
        let c0 = metrics::cost(&problem, &problem.initial_surface(), 2.0);
        assert!(
            metrics::cost(&problem, &truth, 2.0) < 0.5 * c0,
            "{kind}: the work progresses"
        );
    }
    s.stop().await;
}
