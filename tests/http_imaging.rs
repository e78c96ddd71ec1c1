//! Imaging over HTTP: a label map uploaded to `POST /v1/imports` gives the problem the
//! library (and so the CLI) gives, it plans without a violation, and the finished job comes
//! back from `GET /v1/jobs/{id}/export.nii.gz` as a NIfTI label volume. Bad uploads are
//! problem+json naming what is wrong.

#[path = "common/http.rs"]
mod http;

use std::io::Read;
use std::path::PathBuf;
use std::time::Duration;

use ablation_planner::imaging::{self, ImportOptions};
use http::{fields, problem, TestServer};
use reqwest::multipart::{Form, Part};
use serde_json::{json, Value};

fn fixture(name: &str) -> Vec<u8> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/imaging")
        .join(name);
    std::fs::read(p).unwrap()
}

fn options() -> Value {
    let grid: Vec<f64> = (-12..=12).map(f64::from).collect();
    json!({"target": 1, "avoid": 2,
           "frame": {"origin": [10.0, -20.0, 41.0], "u": [1.0, 0.0, 0.0], "v": [0.0, 1.0, 0.0]},
           "grid": {"x": grid, "y": grid}})
}

async fn upload(s: &TestServer, file: Vec<u8>, options: Option<&Value>) -> reqwest::Response {
    let mut form = Form::new().part("file", Part::bytes(file).file_name("upload.nii.gz"));
    if let Some(o) = options {
        form = form.text("options", o.to_string());
    }
    s.client
        .post(s.url("/v1/imports"))
        .multipart(form)
        .send()
        .await
        .unwrap()
}

fn flat(v: &Value) -> Vec<f64> {
    match v {
        Value::Array(a) => a.iter().flat_map(flat).collect(),
        Value::Number(n) => vec![n.as_f64().unwrap()],
        _ => Vec::new(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_plans_and_exports_as_nifti() {
    let s = TestServer::start(|_| {}).await;
    let r = upload(&s, fixture("ras_iso.nii.gz"), Some(&options())).await;
    assert_eq!(r.status(), 200);
    let got: Value = r.json().await.unwrap();

    // The library's import of the same bytes (what `ablation-planner import` prints).
    let lib = imaging::import(
        &fixture("ras_iso.nii.gz"),
        &ImportOptions::from_value(options()).unwrap(),
    )
    .unwrap();
    let lib = serde_json::to_value(&lib).unwrap();
    for k in ["objective", "constraint"] {
        let (a, b) = (flat(&got["problem"][k]), flat(&lib["problem"][k]));
        assert_eq!(a.len(), b.len(), "{k}");
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-9), "{k}");
    }
    assert_eq!(got["problem"]["frame"], lib["problem"]["frame"]);
    assert_eq!(got["import"], lib["import"]);

    // Plan it; a job whose problem has a frame exports.
    let job =
        json!({"problem": got["problem"], "planner": {"kind": "nonlinear-opt", "max_rounds": 10}});
    let id = s.submit(&job).await["id"].as_str().unwrap().to_string();
    let done = s.wait_finished(&id, Duration::from_secs(120)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    let result = s.get_json(&format!("/v1/jobs/{id}/result")).await;
    assert_eq!(result["metrics"]["violating_points"], 0);
    let r = s.get(&format!("/v1/jobs/{id}/export.nii.gz")).await;
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/gzip");
    let gz = r.bytes().await.unwrap();
    let mut nii = Vec::new();
    flate2::read::GzDecoder::new(&gz[..])
        .read_to_end(&mut nii)
        .unwrap();
    assert_eq!(i32::from_le_bytes(nii[0..4].try_into().unwrap()), 348);
    assert_eq!(&nii[344..347], b"n+1");
    // Labels 0-3 only, and tissue was removed.
    let labels = &nii[352..];
    assert!(labels.contains(&1), "no voxel removed");
    assert!(labels.iter().all(|&l| l <= 3));
    // The same with a finer dz is taller.
    let fine = s.get(&format!("/v1/jobs/{id}/export.nii.gz?dz=0.25")).await;
    assert_eq!(fine.status(), 200);
    problem(
        s.get(&format!("/v1/jobs/{id}/export.nii.gz?dz=-1")).await,
        422,
    )
    .await;
    problem(
        s.get(&format!("/v1/jobs/{id}/export.nii.gz?dz=deep")).await,
        400,
    )
    .await;
    problem(
        s.get(&format!("/v1/jobs/{id}/export.nii.gz?depth=1")).await,
        400,
    )
    .await;

    // A problem without a frame (a scenario) has nothing to export to.
    let sid = s
        .submit(
            &json!({"scenario": "two-cut", "planner": {"kind": "nonlinear-opt", "max_rounds": 1}}),
        )
        .await["id"]
        .as_str()
        .unwrap()
        .to_string();
    s.wait_finished(&sid, Duration::from_secs(60)).await;
    let p = problem(s.get(&format!("/v1/jobs/{sid}/export.nii.gz")).await, 422).await;
    assert!(fields(&p).iter().any(|f| f.contains("frame")), "{p}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_uploads_are_problems_naming_what_is_wrong() {
    let s = TestServer::start(|_| {}).await;
    // Not an image at all.
    problem(
        upload(&s, b"hello, not an image".to_vec(), Some(&options())).await,
        415,
    )
    .await;
    // NIfTI-2 is named as unsupported.
    let p = problem(
        upload(&s, fixture("nifti2.nii"), Some(&options())).await,
        415,
    )
    .await;
    assert!(p["detail"].as_str().unwrap().contains("NIfTI-2"), "{p}");
    // A truncated gzip.
    let gz = fixture("ras_iso.nii.gz");
    problem(
        upload(&s, gz[..gz.len() / 2].to_vec(), Some(&options())).await,
        422,
    )
    .await;
    // A label that is not there: the answer lists those that are.
    let mut o = options();
    o["target"] = json!(7);
    let p = problem(upload(&s, fixture("ras_iso.nii.gz"), Some(&o)).await, 422).await;
    assert!(fields(&p).iter().any(|f| f.starts_with("target")), "{p}");
    // Missing parts are 400 naming the part.
    let p = problem(upload(&s, fixture("ras_iso.nii.gz"), None).await, 400).await;
    assert!(fields(&p).contains(&"options".to_string()), "{p}");
    let r = s
        .client
        .post(s.url("/v1/imports"))
        .multipart(Form::new().text("options", options().to_string()))
        .send()
        .await
        .unwrap();
    let p = problem(r, 400).await;
    assert!(fields(&p).contains(&"file".to_string()), "{p}");
    // Options that are not JSON.
    let r = s
        .client
        .post(s.url("/v1/imports"))
        .multipart(
            Form::new()
                .part("file", Part::bytes(fixture("ras_iso.nii.gz")))
                .text("options", "{target: 1"),
        )
        .send()
        .await
        .unwrap();
    problem(r, 400).await;
    // JSON is the DICOMweb import's body: the options alone name what is wrong with it.
    let v = problem(s.post("/v1/imports", &json!({"target": 1})).await, 422).await;
    assert_eq!(fields(&v), ["target", "dicomweb", "options"], "{v}");
    // Neither multipart nor JSON.
    let r = s
        .client
        .post(s.url("/v1/imports"))
        .header("content-type", "text/plain")
        .body("target=1")
        .send()
        .await
        .unwrap();
    problem(r, 400).await;
    s.stop().await;
}
