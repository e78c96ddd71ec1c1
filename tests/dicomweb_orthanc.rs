//! DICOMweb against a real PACS (docs/imaging.md, "DICOMweb"): Orthanc with its DICOMweb
//! plugin, started by each test on 127.0.0.1 (tests/common/orthanc.rs). STOW-RS stores our
//! RTSTRUCT and SEG exports and QIDO-RS lists them; `POST /v1/imports` with
//! `{"dicomweb": {study, series}}` fetches a structure set by WADO-RS and answers exactly
//! what an upload of the same file answers; a SEG series is a 422; a PACS that is gone is a
//! 502 saying why. Without Orthanc these tests say they are skipped, except under
//! `CI=true`, where they fail.

#[path = "common/http.rs"]
mod http;
#[path = "common/orthanc.rs"]
mod orthanc;

use chrono::TimeZone;
use dicom_dictionary_std::tags;
use dicom_object::file::ReadPreamble;
use dicom_object::OpenFileOptions;
use reqwest::multipart::{Form, Part};
use serde_json::{json, Value};

use ablation_planner::control::{self, PlanResult};
use ablation_planner::imaging::{self, ExportFormat, ImportOptions};
use ablation_planner::model::problem::ProblemSpec;
use ablation_planner::service::delivery::dicomweb::{self, Failure};
use http::{fields, problem, TestServer};
use orthanc::Orthanc;

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data/imaging")
            .join(name),
    )
    .unwrap()
}

fn options(target: &str) -> Value {
    let grid: Vec<f64> = (-12..=12).map(f64::from).collect();
    json!({"target": target, "avoid": "Vessel",
           "frame": {"origin": [10.0, -20.0, 41.0], "u": [1.0, 0.0, 0.0], "v": [0.0, 1.0, 0.0]},
           "grid": {"x": grid, "y": grid}})
}

/// The study, series and instance UIDs of a DICOM file (with its preamble).
fn uids(bytes: &[u8]) -> [String; 3] {
    let o = OpenFileOptions::new()
        .read_preamble(ReadPreamble::Never)
        .from_reader(&bytes[128..])
        .unwrap();
    [
        tags::STUDY_INSTANCE_UID,
        tags::SERIES_INSTANCE_UID,
        tags::SOP_INSTANCE_UID,
    ]
    .map(|t| {
        o.element(t)
            .unwrap()
            .to_str()
            .unwrap()
            .trim_end_matches(['\0', ' '])
            .to_string()
    })
}

/// The structure set fixture imported and planned briefly, as its RTSTRUCT and SEG exports.
fn exports() -> (Vec<u8>, Vec<u8>) {
    let o = ImportOptions::from_value(options("GTV")).unwrap();
    let imp = imaging::import(&fixture("rtstruct.dcm"), &o).unwrap();
    let job =
        json!({"problem": imp.problem, "planner": {"kind": "nonlinear-opt", "max_rounds": 15}});
    let res: PlanResult = control::plan(&control::parse_job(job).unwrap()).unwrap();
    let spec: &ProblemSpec = &imp.problem;
    let p = spec.validate().unwrap();
    let t = chrono::Utc.with_ymd_and_hms(2026, 12, 25, 6, 0, 0).unwrap();
    let one = |f| imaging::export_as(spec, &p, &res, f, None, b"dicomweb-job", t).unwrap();
    (one(ExportFormat::Rtstruct), one(ExportFormat::Seg))
}

async fn import_json(s: &TestServer, body: &Value) -> reqwest::Response {
    s.post("/v1/imports", body).await
}

async fn upload(s: &TestServer, file: Vec<u8>, options: &Value) -> reqwest::Response {
    let form = Form::new()
        .part("file", Part::bytes(file).file_name("rtstruct.dcm"))
        .text("options", options.to_string());
    s.client
        .post(s.url("/v1/imports"))
        .multipart(form)
        .send()
        .await
        .unwrap()
}

fn from_pacs(study: &str, series: &str, options: Value) -> Value {
    json!({"dicomweb": {"study": study, "series": series}, "options": options})
}

async fn server_for(pacs: &Orthanc) -> TestServer {
    let url = pacs.dicomweb_url();
    TestServer::start(move |c| c.dicomweb_url = Some(url)).await
}

#[tokio::test]
async fn our_rtstruct_and_seg_are_stored_listed_and_read_back_from_the_pacs() {
    let Some(pacs) = Orthanc::start("our_rtstruct_and_seg_are_stored").await else {
        return;
    };
    let (rt, seg) = exports();
    let ([study, rt_series, rt_sop], [seg_study, seg_series, seg_sop]) = (uids(&rt), uids(&seg));
    assert_eq!(study, seg_study, "both exports are in the source's study");
    assert_ne!(rt_series, seg_series);
    let client = dicomweb::client().unwrap();
    let base = pacs.dicomweb_url();

    let out = dicomweb::stow(&client, &base, vec![rt.clone(), seg.clone()])
        .await
        .unwrap();
    assert_eq!(out.status, 200);
    let stored: Vec<&str> = out
        .stored
        .iter()
        .map(|s| s.sop_instance_uid.as_str())
        .collect();
    assert_eq!(stored, [rt_sop.as_str(), seg_sop.as_str()]);
    assert!(out
        .stored
        .iter()
        .all(|s| s.retrieve_url.is_some() && s.warning.is_none()));

    // QIDO-RS lists both series of the study, by modality.
    let mut listed = dicomweb::qido_series(&client, &base, Some(&study), None)
        .await
        .unwrap();
    listed.sort_by(|a, b| a.modality.cmp(&b.modality));
    let got: Vec<(Option<&str>, &str, Option<u64>)> = listed
        .iter()
        .map(|s| (s.modality.as_deref(), s.series_uid.as_str(), s.instances))
        .collect();
    assert_eq!(
        got,
        [
            (Some("RTSTRUCT"), rt_series.as_str(), Some(1)),
            (Some("SEG"), seg_series.as_str(), Some(1))
        ]
    );
    assert!(listed.iter().all(|s| s.study_uid == study));
    let one = dicomweb::qido_series(&client, &base, None, Some(&seg_series))
        .await
        .unwrap();
    assert_eq!(one.len(), 1);
    assert_eq!(one[0].series_uid, seg_series);

    // WADO-RS gives back the very bytes stored.
    let back = dicomweb::retrieve_series(&client, &base, &study, &seg_series)
        .await
        .unwrap();
    assert_eq!(back, vec![seg.clone()]);
    // Within a limit smaller than the series, the answer is refused, not read.
    let e = dicomweb::retrieve_series_within(&client, &base, &study, &seg_series, 1000)
        .await
        .unwrap_err();
    assert_eq!(e.kind, Failure::TooLarge, "{e}");

    // Over HTTP: the SEG series is no structure set (422 naming the series); our RTSTRUCT
    // imports as its upload does.
    let s = server_for(&pacs).await;
    let v = problem(
        import_json(&s, &from_pacs(&study, &seg_series, options("GTV"))).await,
        422,
    )
    .await;
    assert_eq!(fields(&v), ["dicomweb.series"], "{v}");
    eprintln!("a SEG series: {v}");
    let m = v["errors"][0]["message"].as_str().unwrap();
    assert!(m.contains("SEG") && m.contains("RT Structure Set"), "{m}");
    let r = import_json(
        &s,
        &from_pacs(&study, &rt_series, options("planned removal")),
    )
    .await;
    assert_eq!(r.status(), 200);
    let fetched: Value = r.json().await.unwrap();
    let r = upload(&s, rt.clone(), &options("planned removal")).await;
    assert_eq!(r.status(), 200);
    assert_eq!(fetched, r.json::<Value>().await.unwrap());
    s.stop().await;
}

#[tokio::test]
async fn a_structure_set_in_the_pacs_imports_as_its_upload_does() {
    let Some(pacs) = Orthanc::start("a_structure_set_in_the_pacs_imports").await else {
        return;
    };
    let file = fixture("rtstruct.dcm");
    let [study, series, sop] = uids(&file);
    let client = dicomweb::client().unwrap();
    let out = dicomweb::stow(&client, &pacs.dicomweb_url(), vec![file.clone()])
        .await
        .unwrap();
    assert_eq!(out.stored[0].sop_instance_uid, sop);
    let s = server_for(&pacs).await;

    let r = import_json(&s, &from_pacs(&study, &series, options("GTV"))).await;
    assert_eq!(r.status(), 200);
    let fetched: Value = r.json().await.unwrap();
    let r = upload(&s, file.clone(), &options("GTV")).await;
    assert_eq!(r.status(), 200);
    let uploaded: Value = r.json().await.unwrap();
    assert_eq!(fetched, uploaded);
    assert_eq!(fetched["import"]["image"]["format"], "rtstruct");
    // The problem plans as a job.
    let job = s
        .submit(&json!({"problem": fetched["problem"], "planner": {"kind": "nonlinear-opt", "max_rounds": 2}}))
        .await;
    let done = s
        .wait_finished(
            job["id"].as_str().unwrap(),
            std::time::Duration::from_secs(120),
        )
        .await;
    assert_eq!(done["state"], "succeeded", "{done}");

    // Options naming an ROI the file lacks: the same refusal either way.
    let bad = options("no such ROI");
    let a = problem(
        import_json(&s, &from_pacs(&study, &series, bad.clone())).await,
        422,
    )
    .await;
    let b = problem(upload(&s, file, &bad).await, 422).await;
    assert_eq!(a, b);

    // A series the PACS does not hold, in a study it holds and in one it does not.
    for (st, se) in [(study.as_str(), "1.2.3.4.5"), ("1.2.3.4", series.as_str())] {
        let v = problem(
            import_json(&s, &from_pacs(st, se, options("GTV"))).await,
            422,
        )
        .await;
        assert_eq!(fields(&v), ["dicomweb.series"], "{v}");
        assert!(
            v["detail"].as_str().unwrap().contains("holds no series"),
            "{v}"
        );
    }
    s.stop().await;

    // A series larger than the upload limit is refused as an upload that large would be.
    let url = pacs.dicomweb_url();
    let small = TestServer::start(move |c| {
        c.dicomweb_url = Some(url);
        c.body_limit = 4096;
    })
    .await;
    let body = from_pacs(&study, &series, options("GTV"));
    let v = problem(import_json(&small, &body).await, 413).await;
    assert_eq!(fields(&v), ["dicomweb.series"], "{v}");
    small.stop().await;
}

#[tokio::test]
async fn a_pacs_that_refuses_or_is_gone_says_why() {
    let Some(mut pacs) = Orthanc::start("a_pacs_that_refuses_or_is_gone").await else {
        return;
    };
    let client = dicomweb::client().unwrap();
    let base = pacs.dicomweb_url();
    // Not DICOM: Orthanc answers 400 and stores nothing; the error says so.
    let e = dicomweb::stow(&client, &base, vec![b"not a DICOM file".to_vec()])
        .await
        .unwrap_err();
    eprintln!("STOW of a non-DICOM body: {e}");
    assert_eq!((e.status, e.kind), (Some(400), Failure::Status), "{e}");
    assert!(
        e.to_string()
            .starts_with("the PACS answered 400 Bad Request: "),
        "{e}"
    );
    let file = fixture("rtstruct.dcm");
    let [study, series, _] = uids(&file);
    dicomweb::stow(&client, &base, vec![file]).await.unwrap();
    let s = server_for(&pacs).await;

    pacs.stop();
    let v = problem(
        import_json(&s, &from_pacs(&study, &series, options("GTV"))).await,
        502,
    )
    .await;
    assert_eq!(v["type"], "urn:ablation-planner:problem:upstream");
    eprintln!("502 with Orthanc stopped: {v}");
    let detail = v["detail"].as_str().unwrap().to_lowercase();
    assert!(
        detail.contains("the pacs does not answer") && detail.contains("connection refused"),
        "{v}"
    );
    let e = dicomweb::stow(&client, &base, vec![b"x".to_vec()])
        .await
        .unwrap_err();
    assert_eq!((e.status, e.kind), (None, Failure::Unreachable), "{e}");
    s.stop().await;
}

/// No PACS is needed to refuse these: nothing is sent.
#[tokio::test]
async fn a_dicomweb_import_without_a_pacs_or_with_bad_uids_is_refused() {
    let s = TestServer::start(|_| {}).await;
    let body = from_pacs("1.2.3", "1.2.3.4", options("GTV"));
    let v = problem(import_json(&s, &body).await, 422).await;
    assert_eq!(fields(&v), ["dicomweb"], "{v}");
    assert!(
        v["detail"].as_str().unwrap().contains("--dicomweb-url"),
        "{v}"
    );
    s.stop().await;

    // A PACS on a port nothing listens on: bad UIDs are refused before any request.
    let s =
        TestServer::start(|c| c.dicomweb_url = Some("http://127.0.0.1:9/dicom-web".into())).await;
    let v = problem(
        import_json(&s, &from_pacs("1.2/../../tools", "1.02", options("GTV"))).await,
        422,
    )
    .await;
    assert_eq!(fields(&v), ["dicomweb.study", "dicomweb.series"], "{v}");
    for (body, want) in [
        (
            json!({"dicomweb": {"study": "1.2"}, "options": {}, "extra": 1}),
            vec!["extra", "dicomweb.series"],
        ),
        (
            json!({"dicomweb": {"study": 12, "series": "1.2", "instance": "1"}}),
            vec!["dicomweb.instance", "dicomweb.study", "options"],
        ),
        (json!({"dicomweb": "1.2.3"}), vec!["dicomweb", "options"]),
        (json!({"target": 1}), vec!["target", "dicomweb", "options"]),
    ] {
        let v = problem(import_json(&s, &body).await, 422).await;
        assert_eq!(fields(&v), want, "{body}: {v}");
    }
    problem(import_json(&s, &json!([1, 2])).await, 400).await;
    s.stop().await;
}
