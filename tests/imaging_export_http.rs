//! The DICOM exports over HTTP: an uploaded RT Structure Set plans, and the finished job
//! comes back from `export.rtstruct.dcm` and `export.seg.dcm` as DICOM files in the source's
//! frame of reference, the same instance on every download; a job planned on a scenario is a
//! 409 problem+json that says why.

#[path = "common/http.rs"]
mod http;

use std::path::PathBuf;
use std::time::Duration;

use dicom_dictionary_std::tags;
use dicom_object::file::ReadPreamble;
use dicom_object::OpenFileOptions;
use http::{problem, TestServer};
use reqwest::multipart::{Form, Part};
use serde_json::{json, Value};

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data/imaging")
            .join(name),
    )
    .unwrap()
}

fn text(bytes: &[u8], tag: dicom_core::Tag) -> String {
    let o = OpenFileOptions::new()
        .read_preamble(ReadPreamble::Never)
        .from_reader(&bytes[128..])
        .unwrap();
    o.element(tag)
        .unwrap()
        .to_str()
        .unwrap()
        .trim_end_matches(['\0', ' '])
        .to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_imported_job_downloads_as_rtstruct_and_seg_and_a_scenario_job_is_a_conflict() {
    let s = TestServer::start(|_| {}).await;
    let grid: Vec<f64> = (-12..=12).map(f64::from).collect();
    let options = json!({"target": "GTV", "avoid": "Vessel", "grid": {"x": grid, "y": grid},
        "frame": {"origin": [10.0, -20.0, 41.0], "u": [1.0, 0.0, 0.0], "v": [0.0, 1.0, 0.0]}});
    let form = Form::new()
        .part(
            "file",
            Part::bytes(fixture("rtstruct.dcm")).file_name("rtstruct.dcm"),
        )
        .text("options", options.to_string());
    let r = s
        .client
        .post(s.url("/v1/imports"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let imported: Value = r.json().await.unwrap();
    let for_uid = imported["import"]["frame_of_reference_uid"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(
        imported["problem"]["source"]["frame_of_reference_uid"],
        for_uid
    );

    let job = json!({"problem": imported["problem"],
                     "planner": {"kind": "nonlinear-opt", "max_rounds": 5}});
    let id = s.submit(&job).await["id"].as_str().unwrap().to_string();
    let done = s.wait_finished(&id, Duration::from_secs(120)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    for (path, modality) in [("rtstruct.dcm", "RTSTRUCT"), ("seg.dcm", "SEG")] {
        let url = format!("/v1/jobs/{id}/export.{path}");
        let r = s.get(&url).await;
        assert_eq!(r.status(), 200);
        assert_eq!(r.headers()["content-type"], "application/dicom");
        assert!(r.headers()["content-disposition"]
            .to_str()
            .unwrap()
            .ends_with(&format!("{id}.{path}\"")));
        let a = r.bytes().await.unwrap();
        assert_eq!(&a[128..132], b"DICM");
        assert_eq!(text(&a, tags::MODALITY), modality);
        assert_eq!(text(&a, tags::FRAME_OF_REFERENCE_UID), for_uid);
        let b = s.get(&url).await.bytes().await.unwrap();
        assert_eq!(a, b, "{path}: the same job exports the same instance");
        problem(s.get(&format!("{url}?dz=0")).await, 422).await;
        problem(s.get(&format!("{url}?depth=1")).await, 400).await;
    }

    let sid = s
        .submit(
            &json!({"scenario": "tumor-3d", "planner": {"kind": "nonlinear-opt", "max_rounds": 1}}),
        )
        .await["id"]
        .as_str()
        .unwrap()
        .to_string();
    s.wait_finished(&sid, Duration::from_secs(120)).await;
    for path in ["rtstruct.dcm", "seg.dcm"] {
        let p = problem(s.get(&format!("/v1/jobs/{sid}/export.{path}")).await, 409).await;
        assert!(p["detail"].as_str().unwrap().contains("imported"), "{p}");
    }
    s.stop().await;
}
