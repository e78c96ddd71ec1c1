//! `openapi/openapi.yaml` and the router agree: every documented operation is routed (a
//! live request does not fall through to "no such route" nor get 405), every route is
//! documented, and every `$ref` resolves.

#[path = "common/http.rs"]
mod http;

use std::collections::BTreeSet;

use ablation_planner::service::http::routes;
use ablation_planner::service::Config;
use http::TestServer;
use serde_json::Value;

const METHODS: [&str; 5] = ["get", "post", "put", "delete", "patch"];

fn spec() -> Value {
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.yaml"))
            .unwrap();
    serde_yaml_ng::from_str(&text).unwrap()
}

fn documented(spec: &Value) -> BTreeSet<(String, String)> {
    let mut out = BTreeSet::new();
    for (path, item) in spec["paths"].as_object().unwrap() {
        for m in METHODS {
            if item.get(m).is_some() {
                out.insert((m.to_uppercase(), path.clone()));
            }
        }
    }
    out
}

fn routed() -> BTreeSet<(String, String)> {
    routes::table(&Config::new("unused"))
        .into_iter()
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect()
}

#[test]
fn the_spec_is_openapi_3_1_with_every_ref_resolving() {
    let s = spec();
    assert!(
        s["openapi"].as_str().unwrap().starts_with("3.1"),
        "{}",
        s["openapi"]
    );
    fn walk(v: &Value, root: &Value, refs: &mut usize) {
        match v {
            Value::Object(m) => {
                if let Some(Value::String(r)) = m.get("$ref") {
                    let ptr = r
                        .strip_prefix('#')
                        .unwrap_or_else(|| panic!("external $ref {r}"));
                    assert!(root.pointer(ptr).is_some(), "$ref {r} does not resolve");
                    *refs += 1;
                }
                m.values().for_each(|x| walk(x, root, refs));
            }
            Value::Array(a) => a.iter().for_each(|x| walk(x, root, refs)),
            _ => {}
        }
    }
    let mut refs = 0;
    walk(&s, &s, &mut refs);
    assert!(refs > 50);
    // Every operation has an id and documents its success answer.
    for (path, item) in s["paths"].as_object().unwrap() {
        for m in METHODS {
            if let Some(op) = item.get(m) {
                assert!(op["operationId"].is_string(), "{m} {path}: operationId");
                let codes: Vec<&String> = op["responses"].as_object().unwrap().keys().collect();
                assert!(
                    codes.iter().any(|c| c.starts_with('2')),
                    "{m} {path}: no 2xx"
                );
            }
        }
    }
}

#[test]
fn every_route_is_documented_and_every_documented_route_exists() {
    let (doc, rt) = (documented(&spec()), routed());
    let undocumented: Vec<_> = rt.difference(&doc).collect();
    let unrouted: Vec<_> = doc.difference(&rt).collect();
    assert!(
        undocumented.is_empty(),
        "routes missing from openapi.yaml: {undocumented:?}"
    );
    assert!(
        unrouted.is_empty(),
        "openapi.yaml names routes the router lacks: {unrouted:?}"
    );
}

/// Probes a live server with every (method, path) of both lists, so that the route table
/// cannot drift from the router either.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_answers_on_a_live_server() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let all: BTreeSet<_> = documented(&spec()).union(&routed()).cloned().collect();
    for (method, path) in all {
        let concrete = path
            .replace("{id}", "00000000-0000-0000-0000-000000000000")
            .replace("{name}", "square-well");
        let m = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
        let r = s
            .client
            .request(m, s.url(&concrete))
            .header("content-type", "application/json")
            .body("{}")
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        let body = r.text().await.unwrap_or_default();
        assert_ne!(status, 405, "{method} {path}: method not routed");
        assert!(
            !body.contains("no-such-route"),
            "{method} {path}: not routed: {body}"
        );
        if path.starts_with("/v1/jobs/{id}") && method != "POST" {
            assert_eq!(status, 404, "{method} {path}");
        }
    }
    s.stop().await;
}

/// The `default` keywords of the request schemas, and each list's `limit` default and
/// maximum, are what the service applies (`GET /v1/defaults`): the document copies no
/// default by hand that could drift.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_documented_default_is_the_services() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let d = s.get_json("/v1/defaults").await;
    let doc = spec();
    // Schema -> where its fields' defaults are in /v1/defaults (the first that has it).
    let places: [(&str, &[&str]); 7] = [
        ("GraphSearch", &["/planner/graph-search", "/planner"]),
        ("NonlinearOpt", &["/planner/nonlinear-opt", "/planner"]),
        ("Laser", &["/laser"]),
        ("Plant", &["/control/plant"]),
        ("Control", &["/control"]),
        ("SessionRequest", &["/control"]),
        ("SimulateRequest", &["/planner"]),
    ];
    let same = |a: &Value, b: &Value| match (a.as_f64(), b.as_f64()) {
        (Some(x), Some(y)) => x == y,
        _ => a == b,
    };
    let mut checked = 0;
    for (schema, at) in places {
        let props = doc["components"]["schemas"][schema]["properties"]
            .as_object()
            .unwrap_or_else(|| panic!("no schema {schema}"));
        for (name, p) in props {
            let Some(want) = p.get("default") else {
                continue;
            };
            let served = at
                .iter()
                .find_map(|a| d.pointer(&format!("{a}/{name}")))
                .unwrap_or_else(|| panic!("{schema}.{name}: no default served in {d}"));
            assert!(
                same(want, served),
                "{schema}.{name}: documented {want}, served {served}"
            );
            checked += 1;
        }
    }
    assert!(same(
        &doc["components"]["schemas"]["Seed"]["default"],
        &d["seed"]
    ));
    assert!(checked >= 25, "only {checked} defaults checked");
    for (path, list) in [
        ("/v1/jobs", "jobs"),
        ("/v1/sessions/{id}/steps", "steps"),
        ("/v1/audit", "audit"),
    ] {
        let limit = doc["paths"][path]["get"]["parameters"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["name"] == "limit")
            .unwrap_or_else(|| panic!("{path}: no limit"));
        assert_eq!(
            limit["schema"]["default"], d["paging"][list]["default"],
            "{path}"
        );
        assert_eq!(
            limit["schema"]["maximum"], d["paging"][list]["max"],
            "{path}"
        );
    }
    s.stop().await;
}
