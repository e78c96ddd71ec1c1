//! The browser UI as the service serves it: the app at every page route (deep links), its
//! files from the binary with ETags and gzip, the API's 404 for unknown `/v1/` paths, open
//! without the API key; and the two routes the UI added: a job's request body and the
//! labels of an image file before import.

#[path = "common/http.rs"]
mod http;

use std::io::Read;
use std::path::PathBuf;
use std::time::Duration;

use http::{fast_job, fields, problem, TestServer};
use reqwest::multipart::{Form, Part};
use reqwest::StatusCode;
use serde_json::Value;

fn fixture(name: &str) -> Vec<u8> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/imaging")
        .join(name);
    std::fs::read(p).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_page_route_answers_the_app_and_unknown_api_paths_stay_problems() {
    let s = TestServer::start(|c| c.workers = 0).await;
    for path in [
        "/",
        "/jobs",
        "/jobs/00000000-0000-0000-0000-000000000000",
        "/jobs/not-a-uuid",
        "/sessions/abc",
    ] {
        let r = s.get(path).await;
        assert_eq!(r.status(), StatusCode::OK, "{path}");
        assert!(
            r.headers()["content-type"]
                .to_str()
                .unwrap()
                .starts_with("text/html"),
            "{path}"
        );
        let html = r.text().await.unwrap();
        assert!(
            html.contains(r#"<script type="module" src="/js/app.js">"#),
            "{path}"
        );
    }
    // Unknown paths, under /v1/ or not, are the API's problem+json 404.
    for path in ["/v1/nope", "/v1/jobs/x/nope", "/nope.js", "/jobs/a/b"] {
        let p = problem(s.get(path).await, 404).await;
        assert!(p["detail"].as_str().unwrap().contains(path), "{p}");
    }
    // A POST to a page is not a page.
    let r = s.client.post(s.url("/jobs")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::METHOD_NOT_ALLOWED);
    s.stop().await;
}

/// The policy the UI must run under allows no inline script and no inline handler: every
/// `<script>` has a `src`, and no attribute starts with `on`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_has_no_inline_script_or_handler() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let html = s.get("/").await.text().await.unwrap();
    let mut rest = html.as_str();
    let mut scripts = 0;
    while let Some(i) = rest.find("<script") {
        let tag_end = rest[i..].find('>').unwrap() + i;
        assert!(rest[i..tag_end].contains("src="), "inline script in {html}");
        assert!(
            rest[tag_end + 1..].starts_with("</script>"),
            "script body in {html}"
        );
        scripts += 1;
        rest = &rest[tag_end..];
    }
    assert_eq!(scripts, 1);
    let lower = html.to_lowercase();
    for attr in [
        " onclick=",
        " onload=",
        " onerror=",
        " onsubmit=",
        "javascript:",
    ] {
        assert!(!lower.contains(attr), "{attr} in {html}");
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn files_come_from_the_binary_with_type_etag_and_gzip() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let r = s.get("/js/app.js").await;
    assert_eq!(r.status(), StatusCode::OK);
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .contains("javascript"));
    let etag = r.headers()["etag"].to_str().unwrap().to_string();
    assert!(etag.starts_with('"') && etag.len() > 10, "{etag}");
    // A current ETag is a 304 with no body.
    let r = s
        .client
        .get(s.url("/js/app.js"))
        .header("if-none-match", &etag)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::NOT_MODIFIED);
    assert!(r.bytes().await.unwrap().is_empty());

    // The plotting library: gzip when asked for, the same bytes once inflated.
    let plain = s
        .get("/vendor/plotly-strict.min.js")
        .await
        .bytes()
        .await
        .unwrap();
    assert!(plain.len() > 1_000_000, "{}", plain.len());
    let r = s
        .client
        .get(s.url("/vendor/plotly-strict.min.js"))
        .header("accept-encoding", "gzip")
        .send()
        .await
        .unwrap();
    assert_eq!(r.headers()["content-encoding"], "gzip");
    let z = r.bytes().await.unwrap();
    assert!(z.len() < plain.len() / 2, "{} of {}", z.len(), plain.len());
    let mut inflated = Vec::new();
    flate2::read::GzDecoder::new(&z[..])
        .read_to_end(&mut inflated)
        .unwrap();
    assert_eq!(inflated, plain);
    // Its licence ships beside it.
    let lic = s.get("/vendor/plotly.LICENSE").await.text().await.unwrap();
    assert!(lic.contains("MIT") || lic.contains("Permission is hereby granted"));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_favicon_is_served_and_linked_so_no_page_asks_in_vain() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let r = s.get("/favicon.ico").await;
    assert_eq!(r.status(), StatusCode::OK);
    let ct = r.headers()["content-type"].to_str().unwrap().to_string();
    assert!(ct.starts_with("image/"), "{ct}");
    let icon = r.bytes().await.unwrap();
    // An ICO file: reserved 0, type 1 (icon), at least one image.
    assert_eq!(&icon[..4], &[0, 0, 1, 0]);
    assert!(icon[4] >= 1 && icon.len() > 22);
    for page in ["/", "/jobs", "/jobs/x", "/sessions/x"] {
        let html = s.get(page).await.text().await.unwrap();
        assert!(
            html.contains(r#"<link rel="icon" href="/favicon.ico""#),
            "{page} links no favicon"
        );
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_ui_is_open_without_the_key_and_the_api_is_not() {
    let s = TestServer::start(|c| {
        c.workers = 0;
        c.api_key = Some("k".into());
    })
    .await;
    for path in ["/", "/jobs/x", "/js/app.js", "/style.css"] {
        assert_eq!(s.get(path).await.status(), StatusCode::OK, "{path}");
    }
    problem(s.get("/v1/scenarios").await, 401).await;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_tells_its_scenario_planner_and_request() {
    let s = TestServer::start(|_| {}).await;
    let job = s.submit(&fast_job()).await;
    let id = job["id"].as_str().unwrap();
    assert_eq!(job["scenario"], "square-well");
    assert_eq!(job["planner"], "graph-search");
    let req = s.get_json(&format!("/v1/jobs/{id}/request")).await;
    assert_eq!(req, fast_job());
    // A member sent as null (accepted as absent) is left out, as the PlanJob document has it.
    let mut with_null = fast_job();
    with_null["problem"] = Value::Null;
    let nid = s.submit(&with_null).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let req = s.get_json(&format!("/v1/jobs/{nid}/request")).await;
    assert_eq!(req, fast_job());
    let list = s.get_json("/v1/jobs").await;
    assert_eq!(list["items"][0]["scenario"], "square-well");
    s.wait_finished(id, Duration::from_secs(60)).await;
    // A problem given inline has no scenario; no planner means the default.
    let scenario = s.get_json("/v1/scenarios/square-well").await;
    let inline = s
        .submit(&serde_json::json!({"problem": scenario, "planner": {"kind": "nonlinear-opt", "max_rounds": 1}}))
        .await;
    assert_eq!(inline["scenario"], Value::Null);
    assert_eq!(inline["planner"], "nonlinear-opt");
    problem(
        s.get("/v1/jobs/00000000-0000-0000-0000-000000000000/request")
            .await,
        404,
    )
    .await;
    s.stop().await;
}

async fn inspect(s: &TestServer, name: &str, bytes: Vec<u8>) -> reqwest::Response {
    s.client
        .post(s.url("/v1/imports/inspect"))
        .multipart(Form::new().part("file", Part::bytes(bytes).file_name(name.to_string())))
        .send()
        .await
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn inspect_lists_the_labels_or_rois_a_file_holds() {
    let s = TestServer::start(|c| c.workers = 0).await;
    // The fixtures' label maps hold 1 (sphere), 2 (vessel), 3 (ring).
    for name in ["ras_iso.nii.gz", "ras_iso.nii", "oblique.nii.gz"] {
        let r = inspect(&s, name, fixture(name)).await;
        assert_eq!(r.status(), StatusCode::OK, "{name}");
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["format"], "nifti", "{v}");
        let labels: Vec<i64> = v["labels"]
            .as_array()
            .unwrap()
            .iter()
            .map(|l| l["label"].as_i64().unwrap())
            .collect();
        assert_eq!(labels, [1, 2, 3], "{name}: {v}");
        assert!(v["labels"]
            .as_array()
            .unwrap()
            .iter()
            .all(|l| l["voxels"].as_u64().unwrap() > 0));
        assert_eq!(v["dims"].as_array().unwrap().len(), 3);
    }
    // The structure set: GTV, Vessel, Ring with closed contours; Marker only a POINT.
    let r = inspect(&s, "rtstruct.dcm", fixture("rtstruct.dcm")).await;
    assert_eq!(r.status(), StatusCode::OK);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["format"], "rtstruct", "{v}");
    let rois = v["rois"].as_array().unwrap();
    let names: Vec<&str> = rois.iter().map(|r| r["name"].as_str().unwrap()).collect();
    for n in ["GTV", "Vessel", "Ring"] {
        assert!(names.contains(&n), "{names:?}");
    }
    for r in rois {
        assert!(r["number"].is_i64(), "{r}");
        if r["name"] == "GTV" {
            assert!(r["closed_contours"].as_u64().unwrap() > 0, "{r}");
        }
        if r["name"] == "Marker" {
            assert_eq!(r["closed_contours"], 0, "{r}");
            assert!(r["ignored_contours"].as_u64().unwrap() > 0, "{r}");
        }
    }
    // What inspect reports, import accepts: the first label as target.
    let form = Form::new()
        .part(
            "file",
            Part::bytes(fixture("ras_iso.nii.gz")).file_name("a.nii.gz"),
        )
        .text("options", r#"{"target": [1], "avoid": [2]}"#);
    let r = s
        .client
        .post(s.url("/v1/imports"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn inspect_refuses_what_is_not_an_image_naming_the_part() {
    let s = TestServer::start(|c| c.workers = 0).await;
    let r = s
        .client
        .post(s.url("/v1/imports/inspect"))
        .multipart(Form::new().text("options", "{}"))
        .send()
        .await
        .unwrap();
    let p = problem(r, 400).await;
    assert!(fields(&p).contains(&"file".to_string()), "{p}");
    // Bytes that are neither NIfTI nor DICOM, and an empty file: 4xx problems, no panic.
    for bytes in [b"hello, not an image".to_vec(), Vec::new()] {
        let r = inspect(&s, "x.bin", bytes).await;
        let code = r.status().as_u16();
        assert!((400..500).contains(&code), "{code}");
        problem(r, code).await;
    }
    // A truncated label map is named as such.
    let mut nii = fixture("ras_iso.nii");
    nii.truncate(nii.len() / 2);
    let r = inspect(&s, "t.nii", nii).await;
    let code = r.status().as_u16();
    let p = problem(r, code).await;
    assert!(p["detail"].as_str().unwrap().contains("truncated"), "{p}");
    s.stop().await;
}
