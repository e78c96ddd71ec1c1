//! Every input object refuses a member it does not know: 422 naming it, on every route that
//! takes a body. A misspelt member must not silently take its default (a cut's `theta` for
//! `theta_x` would fire the beam vertically).

#[path = "common/http.rs"]
mod http;

use http::{fields, problem, TestServer};
use reqwest::multipart::{Form, Part};
use serde_json::{json, Value};

fn good_problem() -> Value {
    json!({"grid": {"x": [-2.0, -1.0, 0.0, 1.0, 2.0]}, "objective": [0.0, -1.0, -1.5, -1.0, 0.0],
           "constraint": [-0.2, -1.5, -2.0, -1.5, -0.2], "tissue": {"beta": 2.995, "phi": 1.939},
           "laser": {"w": 0.966}})
}

/// Sets `extra` at the JSON pointer `at` of `v` (an object member) and returns the edit.
fn with_extra(mut v: Value, at: &str, extra: &str) -> Value {
    v.pointer_mut(at)
        .and_then(Value::as_object_mut)
        .unwrap_or_else(|| panic!("no object at {at}"))
        .insert(extra.to_string(), json!(1));
    v
}

async fn assert_names(s: &TestServer, route: &str, body: Value, field: &str) {
    let v = problem(s.post(route, &body).await, 422).await;
    assert!(
        fields(&v).iter().any(|f| f == field),
        "{route}: no field {field} in {v}"
    );
    assert!(
        v["errors"][0]["message"]
            .as_str()
            .is_some_and(|m| m.contains("unknown")),
        "{route}: {v}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_json_route_refuses_an_unknown_member_naming_it() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let simulate = json!({"problem": good_problem(),
                          "cuts": [{"x": 0.0, "theta_x": 0.1, "power": 9.0}]});
    let graph = json!({"problem": good_problem(), "planner": {"kind": "graph-search", "k_f": 100},
                       "control": {"mode": "feedback", "plant": {"beta": 2.9, "phi": 1.9}}});
    let nlp = json!({"problem": good_problem(), "planner": {"kind": "nonlinear-opt"}});
    let bare = json!({"problem": good_problem(), "planner": {"k_f": 100}});
    let session = json!({"problem": good_problem(), "planner": {"k_f": 100},
                         "plant": {"beta": 2.9, "phi": 1.9}});
    let cases: Vec<(&str, Value, &str, &str)> = vec![
        ("/v1/simulate", simulate.clone(), "", "colour"),
        ("/v1/simulate", simulate.clone(), "/problem", "objectve"),
        ("/v1/simulate", simulate.clone(), "/problem/grid", "z"),
        ("/v1/simulate", simulate.clone(), "/problem/tissue", "bta"),
        ("/v1/simulate", simulate.clone(), "/problem/laser", "width"),
        ("/v1/simulate", simulate.clone(), "/cuts/0", "theta"),
        ("/v1/jobs", graph.clone(), "", "colour"),
        ("/v1/jobs", graph.clone(), "/planner", "kf"),
        ("/v1/jobs", graph.clone(), "/control", "modes"),
        ("/v1/jobs", graph.clone(), "/control/plant", "noise"),
        ("/v1/jobs", graph.clone(), "/problem/tissue", "bta"),
        ("/v1/jobs", nlp.clone(), "/planner", "iterations"),
        ("/v1/jobs", bare.clone(), "/planner", "kf"),
        ("/v1/sessions", session.clone(), "", "colour"),
        ("/v1/sessions", session.clone(), "/planner", "kf"),
        ("/v1/sessions", session.clone(), "/plant", "noise"),
        ("/v1/sessions", session.clone(), "/problem/tissue", "bta"),
    ];
    for (route, body, at, extra) in cases {
        let field = if at.is_empty() {
            extra.to_string()
        } else {
            let dotted = at.trim_start_matches('/').replace('/', ".");
            // `/cuts/0` is `cuts[0]`.
            let dotted = dotted.replace(".0", "[0]");
            format!("{dotted}.{extra}")
        };
        assert_names(&s, route, with_extra(body, at, extra), &field).await;
    }
    // An observation, on a live session.
    let r = s
        .post(
            "/v1/sessions",
            &json!({"scenario": "square-well", "planner": {"k_f": 100}}),
        )
        .await;
    assert_eq!(r.status(), 201, "{}", r.text().await.unwrap());
    let sess: Value = r.json().await.unwrap();
    let id = sess["id"].as_str().unwrap();
    let route = format!("/v1/sessions/{id}/observations");
    assert_names(&s, &route, json!({"step": 1, "heigths": []}), "heigths").await;
    // Nothing was queued.
    assert!(s.get_json("/v1/jobs").await["items"]
        .as_array()
        .unwrap()
        .is_empty());
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_imports_form_refuses_unknown_options_and_parts() {
    let s = TestServer::start(|_| {}).await;
    let image = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/imaging/ras_iso.nii.gz"
    ))
    .unwrap();
    let options = json!({"target": 1, "frame": {"origin": [0.0, 0.0, 0.0]},
                         "grid": {"x": [-1.0, 0.0, 1.0], "y": [-1.0, 0.0, 1.0]}, "tissue": {"beta": 2.9, "phi": 1.9}});
    for (at, extra, field) in [
        ("", "colour", "colour"),
        ("/frame", "w", "frame.w"),
        ("/grid", "z", "grid.z"),
        ("/tissue", "bta", "tissue.bta"),
    ] {
        let o = with_extra(options.clone(), at, extra);
        let form = Form::new()
            .part("file", Part::bytes(image.clone()).file_name("a.nii.gz"))
            .text("options", o.to_string());
        let r = s
            .client
            .post(s.url("/v1/imports"))
            .multipart(form)
            .send()
            .await
            .unwrap();
        let v = problem(r, 422).await;
        assert!(fields(&v).iter().any(|f| f == field), "{field}: {v}");
    }
    // A part the form does not take (a misnamed `options`).
    let form = Form::new()
        .part("file", Part::bytes(image.clone()).file_name("a.nii.gz"))
        .text("option", options.to_string());
    let r = s
        .client
        .post(s.url("/v1/imports"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    let v = problem(r, 422).await;
    assert!(fields(&v).contains(&"option".to_string()), "{v}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_planner_without_kind_is_the_graph_search() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let job = s
        .submit(&json!({"scenario": "square-well", "planner": {"k_f": 2000}}))
        .await;
    assert!(job["id"].is_string(), "{job}");
    let page = s.get_json("/v1/jobs").await;
    assert_eq!(page["items"].as_array().unwrap().len(), 1, "{page}");
    assert!(page.get("jobs").is_none(), "{page}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn list_routes_refuse_an_unknown_query_parameter_naming_it() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let r = s
        .post(
            "/v1/sessions",
            &json!({"scenario": "square-well", "planner": {"k_f": 100}}),
        )
        .await;
    assert_eq!(r.status(), 201);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    for (path, param) in [
        ("/v1/jobs?stat=running".to_string(), "stat"),
        (
            format!("/v1/sessions/{id}/steps?limit=5&afterr=2"),
            "afterr",
        ),
    ] {
        let v = problem(s.get(&path).await, 400).await;
        assert!(fields(&v).iter().any(|f| f == param), "{path}: {v}");
    }
    // The parameters each takes are accepted.
    assert_eq!(s.get("/v1/jobs?state=queued&limit=5").await.status(), 200);
    let steps = format!("/v1/sessions/{id}/steps?limit=5&after=0");
    assert_eq!(s.get(&steps).await.status(), 200);
    s.stop().await;
}
