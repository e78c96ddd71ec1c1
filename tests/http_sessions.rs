//! Feedback sessions over HTTP: driven to `done` with observations from the simulator
//! (`POST /v1/simulate`), stepped on a simulated plant, retried, resumed after a restart,
//! paged, observed in batches, and their bad input refused. How a session compares with a
//! feedback job, and what an identifying session reports, is tests/http_session_feedback.rs.

#[path = "common/http.rs"]
mod http;
#[path = "common/sessions.rs"]
mod sessions;

use std::time::Duration;

use http::{fields, problem, TestServer};
use serde_json::{json, Value};
use sessions::{advance, all_steps, create, measure, session_req};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_feedback_session_driven_to_done_with_observations_from_the_simulator() {
    let s = TestServer::start(|_| {}).await;
    let sess = create(&s, &session_req()).await;
    let id = sess["id"].as_str().unwrap().to_string();
    assert_eq!(sess["state"], "active");
    assert_eq!(sess["cuts_done"], 0);
    assert_eq!(sess["initial_metrics"]["cost"], 240.0);
    assert!(sess["last_step"].is_null(), "{sess}");
    assert_eq!(sess["steps_total"], 0);
    assert_eq!(sess["observations"], 0);
    assert_eq!(sess["links"]["steps"], format!("/v1/sessions/{id}/steps"));
    let mut next = sess["next_cut"].clone();
    assert!(next["power"].as_f64().unwrap() > 0.0, "{sess}");

    let mut cuts: Vec<Value> = Vec::new();
    let mut costs = vec![240.0];
    let mut last = Value::Null;
    for step in 1..=20 {
        cuts.push(next.clone());
        let points = measure(&s, &cuts).await;
        // Alternate the two observation shapes: points [[x, y, z]] and heights on the grid.
        let body = if step % 2 == 1 {
            json!({"points": points, "step": step})
        } else {
            json!({"heights": points.iter().map(|p| p[2].clone()).collect::<Vec<_>>()})
        };
        let r = s
            .post(&format!("/v1/sessions/{id}/observations"), &body)
            .await;
        assert_eq!(r.status(), 200, "step {step}");
        last = r.json().await.unwrap();
        assert_eq!(last["step"], step);
        assert_eq!(last["cut"], *cuts.last().unwrap());
        costs.push(last["metrics"]["cost"].as_f64().unwrap());
        if last["done"] == true {
            break;
        }
        next = last["next_cut"].clone();
        assert!(next.is_object(), "{last}");
    }
    assert_eq!(
        last["done"], true,
        "the session ends within its cut budget: {last}"
    );
    assert!(
        matches!(last["reason"].as_str(), Some("converged" | "max_cuts")),
        "{last}"
    );
    assert!(last["next_cut"].is_null());
    assert!(
        costs.last().unwrap() < &(0.5 * 240.0),
        "C* halves at least: {costs:?}"
    );
    // (No claim on violations here: heights on the grid drop the sideways motion of the
    // points that angled cuts cause, so the planner sees an approximation of the truth.)
    assert!(last["metrics"]["violating_points"].is_u64());

    let full = s.get_json(&format!("/v1/sessions/{id}")).await;
    assert_eq!(full["state"], "done");
    assert_eq!(full["done"], true);
    assert_eq!(full["steps_total"], cuts.len());
    // One cut per observation: as many steps as cuts.
    assert_eq!(full["observations"], cuts.len());
    assert_eq!(
        full["last_step"]["step"], last["step"],
        "the summary carries the last step"
    );
    assert_eq!(full["last_step"]["cut"], last["cut"]);
    assert!(
        full.get("history").is_none(),
        "the history is paged: {full}"
    );
    let hist = all_steps(&s, &id, 2).await;
    assert_eq!(hist.len(), cuts.len());
    assert_eq!(full["cuts_done"], cuts.len());
    for (k, h) in hist.iter().enumerate() {
        assert_eq!(h["step"], k + 1);
        assert_eq!(h["cut"], cuts[k]);
        assert_eq!(h["observed"].as_array().unwrap().len(), 100);
        assert_eq!(h["metrics"]["cost"].as_f64().unwrap(), costs[k + 1]);
    }
    // Done: no more observations.
    let p = problem(
        s.post(
            &format!("/v1/sessions/{id}/observations"),
            &json!({"points": measure(&s, &cuts).await}),
        )
        .await,
        409,
    )
    .await;
    assert!(p["detail"].as_str().unwrap().contains("done"), "{p}");
    // A session without a plant cannot advance.
    problem(
        s.post(&format!("/v1/sessions/{id}/advance"), &json!({}))
            .await,
        409,
    )
    .await;

    assert_eq!(s.delete(&format!("/v1/sessions/{id}")).await.status(), 204);
    problem(s.get(&format!("/v1/sessions/{id}")).await, 404).await;
    problem(s.delete(&format!("/v1/sessions/{id}")).await, 404).await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_plant_session_advances_to_done_on_the_simulated_plant() {
    let s = TestServer::start(|_| {}).await;
    let mut req = session_req();
    // The paper's mismatch: true beta and phi 5 % below nominal, with sensor noise.
    req["plant"] = json!({"beta": 2.845, "phi": 1.842, "noise_std": 0.01});
    req["planner"]["max_cuts"] = json!(6);
    let sess = create(&s, &req).await;
    let id = sess["id"].as_str().unwrap().to_string();
    assert_eq!(sess["plant"], true);
    let mut steps = Vec::new();
    loop {
        let v = advance(&s, &id).await;
        steps.push(v.clone());
        if v["done"] == true {
            break;
        }
        assert!(steps.len() <= 6);
    }
    let last = steps.last().unwrap();
    assert_eq!(last["reason"], "max_cuts", "{last}");
    assert_eq!(steps.len(), 6);
    assert!(last["metrics"]["cost"].as_f64().unwrap() < 240.0);
    let full = s.get_json(&format!("/v1/sessions/{id}")).await;
    assert_eq!(full["steps_total"], 6);
    assert_eq!(full["observations"], 6);
    assert_eq!(full["last_step"]["step"], 6);
    let paged = all_steps(&s, &id, 50).await;
    let key = |v: &Value| (v["step"].clone(), v["cut"].clone());
    assert_eq!(
        paged.iter().map(key).collect::<Vec<_>>(),
        steps.iter().map(key).collect::<Vec<_>>()
    );
    // The robot's route is closed for a plant session; advancing a done one is 409.
    problem(
        s.post(
            &format!("/v1/sessions/{id}/observations"),
            &json!({"heights": vec![0.0; 100]}),
        )
        .await,
        409,
    )
    .await;
    problem(
        s.post(&format!("/v1/sessions/{id}/advance"), &json!({}))
            .await,
        409,
    )
    .await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_retried_observation_with_its_step_is_not_counted_twice() {
    let s = TestServer::start(|_| {}).await;
    let sess = create(&s, &session_req()).await;
    let id = sess["id"].as_str().unwrap();
    let cuts = vec![sess["next_cut"].clone()];
    let obs = json!({"points": measure(&s, &cuts).await, "step": 1});
    let a: Value = s
        .post(&format!("/v1/sessions/{id}/observations"), &obs)
        .await
        .json()
        .await
        .unwrap();
    let b: Value = s
        .post(&format!("/v1/sessions/{id}/observations"), &obs)
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(a["step"], 1);
    assert_eq!(a["next_cut"], b["next_cut"]);
    assert_eq!(a["at"], b["at"], "the recorded step, answered again");
    assert_eq!(
        s.get_json(&format!("/v1/sessions/{id}")).await["cuts_done"],
        1
    );
    let p = problem(
        s.post(
            &format!("/v1/sessions/{id}/observations"),
            &json!({"points": measure(&s, &cuts).await, "step": 5}),
        )
        .await,
        409,
    )
    .await;
    assert!(p["detail"].as_str().unwrap().contains("step 2"), "{p}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_resumes_after_a_restart_with_the_same_answers() {
    let dir = tempfile::tempdir().unwrap();
    let s = TestServer::start_in(dir.path(), |_| {}).await;
    let sess = create(&s, &session_req()).await;
    let id = sess["id"].as_str().unwrap().to_string();
    let mut cuts = vec![sess["next_cut"].clone()];
    let first: Value = s
        .post(
            &format!("/v1/sessions/{id}/observations"),
            &json!({"points": measure(&s, &cuts).await}),
        )
        .await
        .json()
        .await
        .unwrap();
    cuts.push(first["next_cut"].clone());
    s.stop().await;

    let s = TestServer::start_in(dir.path(), |_| {}).await;
    let before = s.get_json(&format!("/v1/sessions/{id}")).await;
    assert_eq!(before["cuts_done"], 1);
    assert_eq!(before["next_cut"], cuts[1]);
    let second: Value = s
        .post(
            &format!("/v1/sessions/{id}/observations"),
            &json!({"points": measure(&s, &cuts).await}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(second["step"], 2);

    // A twin session stepped without a restart answers the same cuts (decisions are
    // deterministic by seed and step).
    let twin = create(&s, &session_req()).await;
    assert_eq!(twin["next_cut"], cuts[0]);
    let tid = twin["id"].as_str().unwrap();
    let t1: Value = s
        .post(
            &format!("/v1/sessions/{tid}/observations"),
            &json!({"points": measure(&s, &cuts[..1]).await}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(t1["next_cut"], cuts[1]);
    let t2: Value = s
        .post(
            &format!("/v1/sessions/{tid}/observations"),
            &json!({"points": measure(&s, &cuts).await}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(t2["next_cut"], second["next_cut"]);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_sessions_and_observations_are_422_naming_the_field() {
    let s = TestServer::start(|_| {}).await;
    let cases = [
        (json!({"scenario": "nope"}), "scenario"),
        (json!({}), "problem"),
        (
            json!({"scenario": "square-well", "plant": {"beta": -1.0, "phi": 1.0}}),
            "control.plant.beta",
        ),
        (
            json!({"scenario": "square-well", "plant": {"beta": 1.0, "phi": 1.0,
                   "patches": [{"x": [1.0, 0.0], "beta": 1.0, "phi": 1.0}]}}),
            "control.plant.patches[0].x",
        ),
        (
            json!({"scenario": "square-well", "plant": {"beta": 1.0, "phi": 1.0, "order": 11}}),
            "control.plant.order",
        ),
        (
            json!({"scenario": "square-well", "plant": {"beta": 1.0, "phi": 1.0, "dropout": -0.1}}),
            "control.plant.dropout",
        ),
        (
            json!({"scenario": "square-well", "plant": {"beta": 1.0, "phi": 1.0, "outlier_rate": -1}}),
            "control.plant.outlier_rate",
        ),
        (
            json!({"scenario": "square-well", "plant": {"beta": 1.0, "phi": 1.0, "focus": 1}}),
            "",
        ),
        (
            json!({"scenario": "square-well", "planner": {"kind": "graph-search", "k_f": 0}}),
            "planner.k_f",
        ),
        (json!({"scenario": "square-well", "mode": "feedback"}), ""),
    ];
    for (body, field) in cases {
        let p = problem(s.post("/v1/sessions", &body).await, 422).await;
        assert!(fields(&p).iter().any(|f| f.contains(field)), "{body}: {p}");
    }
    let sess = create(&s, &session_req()).await;
    let id = sess["id"].as_str().unwrap();
    let url = format!("/v1/sessions/{id}/observations");
    let mut heights: Vec<Value> = vec![json!(0.0); 100];
    heights[3] = json!("deep");
    let cases = [
        (json!({"heights": [0.0, 1.0]}), "heights"),
        (json!({"heights": heights}), "heights[3]"),
        (json!({"heights": vec![Value::Null; 100]}), "heights"),
        (json!({"points": [[0.0, 0.0, 0.0]]}), "points"),
        (json!({"points": [[0.0, 0.0]]}), "points[0]"),
        (json!({}), "heights"),
        (
            json!({"heights": vec![0.0; 100], "points": vec![[0.0, 0.0, 0.0]; 100]}),
            "points",
        ),
        (json!({"heights": vec![0.0; 100], "extra": 1}), ""),
    ];
    for (body, field) in cases {
        let p = problem(s.post(&url, &body).await, 422).await;
        assert!(fields(&p).iter().any(|f| f.contains(field)), "{body}: {p}");
    }
    problem(
        s.post(
            "/v1/sessions/00000000-0000-0000-0000-000000000000/observations",
            &json!({"heights": []}),
        )
        .await,
        404,
    )
    .await;
    problem(
        s.post("/v1/sessions/whatever/advance", &json!({})).await,
        404,
    )
    .await;
    // Nothing of that was recorded.
    assert_eq!(
        s.get_json(&format!("/v1/sessions/{id}")).await["cuts_done"],
        0
    );
    tokio::time::sleep(Duration::from_millis(10)).await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_3d_session_takes_heights_as_rows_or_row_major() {
    let s = TestServer::start(|_| {}).await;
    let xs: Vec<f64> = (0..9).map(|i| -2.0 + 0.5 * i as f64).collect();
    let objective: Vec<Vec<f64>> = xs
        .iter()
        .map(|y| {
            xs.iter()
                .map(|x| {
                    if x.abs() <= 1.0 && y.abs() <= 1.0 {
                        -1.0
                    } else {
                        0.0
                    }
                })
                .collect()
        })
        .collect();
    let problem_spec = json!({"grid": {"x": xs, "y": xs}, "objective": objective,
                              "tissue": {"beta": 2.995, "phi": 1.939}});
    let req = json!({"problem": problem_spec, "planner": {"kind": "graph-search", "k_f": 500, "max_cuts": 2}});
    let sess = create(&s, &req).await;
    let id = sess["id"].as_str().unwrap();
    assert!(sess["scenario"].is_null());
    let mut cuts = vec![sess["next_cut"].clone()];
    for step in 1..=2 {
        let sim: Value = s
            .post(
                "/v1/simulate",
                &json!({"problem": problem_spec, "cuts": cuts}),
            )
            .await
            .json()
            .await
            .unwrap();
        let z: Vec<f64> = sim["points"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p[2].as_f64().unwrap())
            .collect();
        // A sensor misses some heights: null, no information.
        let z: Vec<Value> = z
            .iter()
            .enumerate()
            .map(|(i, h)| if i % 7 == 3 { Value::Null } else { json!(h) })
            .collect();
        let body = if step == 1 {
            json!({"heights": z.chunks(9).map(|r| r.to_vec()).collect::<Vec<_>>()})
        } else {
            json!({"heights": z})
        };
        let r = s
            .post(&format!("/v1/sessions/{id}/observations"), &body)
            .await;
        assert_eq!(r.status(), 200);
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["observed"].as_array().unwrap().len(), 81);
        assert_eq!(v["observed"][10][1], -1.5, "3-D points carry their y");
        if v["done"] == true {
            assert_eq!(v["reason"], "max_cuts");
            break;
        }
        cuts.push(v["next_cut"].clone());
    }
    let mut rows = vec![vec![0.0; 9]; 9];
    rows[4].pop();
    let p = problem(
        s.post(
            &format!("/v1/sessions/{id}/observations"),
            &json!({"heights": rows}),
        )
        .await,
        422,
    )
    .await;
    assert!(fields(&p).contains(&"heights[4]".to_string()), "{p}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn steps_page_with_limit_and_after_and_refuse_bad_ones() {
    let s = TestServer::start(|_| {}).await;
    let mut req = session_req();
    req["plant"] = json!({"beta": 2.995, "phi": 1.939});
    req["planner"]["max_cuts"] = json!(5);
    let id = create(&s, &req).await["id"].as_str().unwrap().to_string();
    let empty = s.get_json(&format!("/v1/sessions/{id}/steps")).await;
    assert_eq!(empty, json!({"items": [], "next": null}));
    for _ in 0..5 {
        advance(&s, &id).await;
    }
    let page = s
        .get_json(&format!("/v1/sessions/{id}/steps?limit=2&after=1"))
        .await;
    let steps: Vec<_> = page["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v["step"].as_u64().unwrap())
        .collect();
    assert_eq!(steps, vec![2, 3]);
    assert_eq!(
        page["next"],
        format!("/v1/sessions/{id}/steps?limit=2&after=3")
    );
    // The last page (exactly full) has no next; past the end is empty.
    let tail = s
        .get_json(&format!("/v1/sessions/{id}/steps?limit=2&after=3"))
        .await;
    assert_eq!(tail["items"].as_array().unwrap().len(), 2);
    assert!(tail["next"].is_null(), "{tail}");
    let past = s
        .get_json(&format!("/v1/sessions/{id}/steps?after=99"))
        .await;
    assert_eq!(past, json!({"items": [], "next": null}));
    assert_eq!(all_steps(&s, &id, 1).await.len(), 5);
    for bad in ["limit=0", "limit=501", "limit=x", "after=-1", "after=1.5"] {
        let p = problem(s.get(&format!("/v1/sessions/{id}/steps?{bad}")).await, 400).await;
        let name = bad.split('=').next().unwrap();
        assert!(p["detail"].as_str().unwrap().contains(name), "{bad}: {p}");
    }
    problem(
        s.get("/v1/sessions/00000000-0000-4000-8000-000000000000/steps")
            .await,
        404,
    )
    .await;
    s.stop().await;
}

/// A session with `observe_every`: each step answers a batch `next_cuts` (at most n cuts,
/// `next_cut` its first); the robot executes them all and observes once, `step` counts the
/// cuts; a retried observation answers the recorded step; a bad value is 422 naming the
/// field; a plant session's advance runs the whole batch.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_observing_every_n_cuts_answers_batches() {
    let s = TestServer::start(|_| {}).await;
    let mut req = session_req();
    req["observe_every"] = json!(3);
    let sess = create(&s, &req).await;
    let id = sess["id"].as_str().unwrap().to_string();
    let mut batch = sess["next_cuts"].as_array().unwrap().clone();
    assert!(!batch.is_empty() && batch.len() <= 3, "{sess}");
    assert_eq!(sess["next_cut"], batch[0]);
    let mut cuts: Vec<Value> = Vec::new();
    let mut last = Value::Null;
    for _ in 0..6 {
        cuts.extend(batch.iter().cloned());
        let body = json!({"points": measure(&s, &cuts).await, "step": cuts.len()});
        let url = format!("/v1/sessions/{id}/observations");
        let r = s.post(&url, &body).await;
        assert_eq!(r.status(), 200);
        last = r.json().await.unwrap();
        assert_eq!(last["step"], cuts.len(), "{last}");
        assert_eq!(last["cuts"], json!(batch), "the step executed the batch");
        assert_eq!(last["cut"], batch[0]);
        // The same observation again answers the recorded step.
        let again: Value = s.post(&url, &body).await.json().await.unwrap();
        assert_eq!(again["step"], last["step"]);
        assert_eq!(again["next_cuts"], last["next_cuts"]);
        if last["done"] == true {
            assert_eq!(last["next_cuts"], json!([]));
            break;
        }
        batch = last["next_cuts"].as_array().unwrap().clone();
        assert!(!batch.is_empty() && batch.len() <= 3, "{last}");
        assert_eq!(last["next_cut"], batch[0]);
    }
    assert!(
        cuts.len() > 6,
        "batches of more than one cut: {}",
        cuts.len()
    );
    let full = s.get_json(&format!("/v1/sessions/{id}")).await;
    assert_eq!(full["cuts_done"], cuts.len());
    assert_eq!(full["next_cuts"], last["next_cuts"]);
    let steps = all_steps(&s, &id, 2).await;
    assert!(steps.len() < cuts.len(), "one step per batch");
    // The counters: one observation per step, every cut of every batch; `steps_total`
    // (deprecated) keeps counting cuts, as it always did.
    assert_eq!(full["observations"], steps.len(), "{full}");
    assert_eq!(full["cuts_done"], cuts.len());
    assert_eq!(full["steps_total"], cuts.len());
    let executed: Vec<Value> = steps
        .iter()
        .flat_map(|st| st["cuts"].as_array().unwrap().clone())
        .collect();
    assert_eq!(executed, cuts, "the steps hold every executed cut in order");

    // A plant session advances a whole batch per step.
    let mut preq = req.clone();
    preq["plant"] = json!({"beta": 2.85, "phi": 1.84, "noise_std": 0.01});
    preq["identify"] = json!(true);
    let p = create(&s, &preq).await;
    let pid = p["id"].as_str().unwrap();
    let n = p["next_cuts"].as_array().unwrap().len();
    let a = advance(&s, pid).await;
    assert_eq!(a["step"], n, "{a}");
    assert_eq!(a["cuts"], p["next_cuts"]);
    assert!(a["estimate"]["beta"].is_number(), "{a}");

    for bad in [json!(0), json!(2.5), json!(100_001)] {
        let mut b = session_req();
        b["observe_every"] = bad.clone();
        let pr = problem(s.post("/v1/sessions", &b).await, 422).await;
        assert!(
            fields(&pr).iter().any(|f| f.contains("observe_every")),
            "{bad}: {pr}"
        );
    }
    s.stop().await;
}
