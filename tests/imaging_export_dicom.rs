//! DICOM export of a result (docs/model.md 7.1): an RT Structure Set and a Segmentation in
//! the source's patient space. Both pass `dciodvfy` (Debian's dicom3tools) with no errors
//! and read back with pydicom and highdicom (tests/dicom_readback.py) to the job's regions;
//! the RTSTRUCT also reads back through this crate's own importer. With `CI=true` a missing
//! `dciodvfy`, pydicom or highdicom fails these tests; elsewhere those checks are skipped
//! with a message (the checks in Rust still run).

use std::path::{Path, PathBuf};
use std::process::Command;

use chrono::TimeZone;
use dicom_dictionary_std::tags;
use dicom_object::file::ReadPreamble;
use dicom_object::OpenFileOptions;
use serde_json::{json, Value};

use ablation_planner::control::{self, PlanResult};
use ablation_planner::imaging::{
    self, export_labels, source::derived_uid, ExportFormat, ImportOptions,
};
use ablation_planner::model::problem::ProblemSpec;

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/imaging")
        .join(name)
}

fn in_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true" || v == "1")
}

/// A tool this test needs is missing: a failure in CI, a message elsewhere.
fn missing(what: &str) {
    assert!(!in_ci(), "CI=true but {what}");
    eprintln!("skipped: {what}");
}

/// Imports `file` with `options` and plans it briefly with the nonlinear planner.
fn planned(file: &str, options: Value) -> (ProblemSpec, PlanResult) {
    let o = ImportOptions::from_value(options).unwrap();
    let imp = imaging::import(&std::fs::read(data(file)).unwrap(), &o).unwrap();
    let job =
        json!({"problem": imp.problem, "planner": {"kind": "nonlinear-opt", "max_rounds": 15}});
    let res = control::plan(&control::parse_job(job).unwrap()).unwrap();
    (imp.problem, res)
}

fn axis_options(target: Value, avoid: Value) -> Value {
    let grid: Vec<f64> = (-12..=12).map(f64::from).collect();
    json!({"target": target, "avoid": avoid,
           "frame": {"origin": [10.0, -20.0, 41.0], "u": [1.0, 0.0, 0.0], "v": [0.0, 1.0, 0.0]},
           "grid": {"x": grid, "y": grid}})
}

fn export(spec: &ProblemSpec, res: &PlanResult, format: ExportFormat) -> Vec<u8> {
    let p = spec.validate().unwrap();
    let t = chrono::Utc.with_ymd_and_hms(2026, 12, 25, 6, 0, 0).unwrap();
    imaging::export_as(spec, &p, res, format, None, b"test-job", t).unwrap()
}

/// Runs dciodvfy on `path`, which must name the IOD `iod`; its error lines (none expected).
fn dciodvfy(path: &Path, iod: &str) -> Option<Vec<String>> {
    let out = match Command::new("dciodvfy").arg(path).output() {
        Ok(o) => o,
        Err(_) => {
            missing("dciodvfy is not installed (Debian: apt-get install dicom3tools)");
            return None;
        }
    };
    let text =
        String::from_utf8_lossy(&out.stderr).to_string() + &String::from_utf8_lossy(&out.stdout);
    eprintln!("dciodvfy {}:\n{text}", path.display());
    assert!(
        text.lines().any(|l| l.trim() == iod),
        "dciodvfy did not read {} as {iod}:\n{text}",
        path.display()
    );
    Some(
        text.lines()
            .filter(|l| l.starts_with("Error"))
            .map(str::to_string)
            .collect(),
    )
}

/// Label counts of the job's NIfTI-export volume, by ROI name.
fn expected(spec: &ProblemSpec, res: &PlanResult, extra: Value) -> Value {
    let p = spec.validate().unwrap();
    let vol = export_labels(&p, res, None).unwrap();
    let count = |l: u8| vol.labels.iter().filter(|&&x| x == l).count();
    let src = spec.source.as_ref().unwrap();
    let mut e = json!({
        "labels": {"planned removal": count(1), "target left": count(2), "overcut": count(3)},
        "voxel_volume": vol.spacing.iter().product::<f64>(),
        "dims": vol.dims,
        "frame_of_reference_uid": src.frame_of_reference_uid,
        "source_rois": src.rois.iter().map(|r| r.name.clone()).collect::<Vec<_>>(),
    });
    for (k, v) in extra.as_object().unwrap() {
        e[k] = v.clone();
    }
    e
}

/// Writes both exports, validates them and reads them back with pydicom / highdicom.
fn check_with_tools(spec: &ProblemSpec, res: &PlanResult, extra: Value) {
    let dir = tempfile::tempdir().unwrap();
    let rt = dir.path().join("plan.rtstruct.dcm");
    let seg = dir.path().join("plan.seg.dcm");
    std::fs::write(&rt, export(spec, res, ExportFormat::Rtstruct)).unwrap();
    std::fs::write(&seg, export(spec, res, ExportFormat::Seg)).unwrap();
    for (f, iod) in [(&rt, "RTStructureSet"), (&seg, "Segmentation")] {
        if let Some(errors) = dciodvfy(f, iod) {
            assert!(errors.is_empty(), "{}: {errors:#?}", f.display());
        }
    }
    let exp = dir.path().join("expected.json");
    std::fs::write(&exp, expected(spec, res, extra).to_string()).unwrap();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/dicom_readback.py");
    let out = match Command::new("python3")
        .arg(&script)
        .args([&exp, &rt, &seg])
        .output()
    {
        Ok(o) => o,
        Err(_) => return missing("python3 is not installed"),
    };
    let err = String::from_utf8_lossy(&out.stderr);
    if out.status.code() == Some(3) {
        return missing(&format!(
            "pydicom or highdicom is missing (pip install pydicom highdicom): {err}"
        ));
    }
    assert!(out.status.success(), "readback: {err}");
    eprintln!("readback: {}", String::from_utf8_lossy(&out.stdout));
}

fn open(bytes: &[u8]) -> dicom_object::DefaultDicomObject {
    OpenFileOptions::new()
        .read_preamble(ReadPreamble::Never)
        .from_reader(&bytes[128..])
        .unwrap()
}

fn text(o: &dicom_object::DefaultDicomObject, tag: dicom_core::Tag) -> String {
    o.element(tag)
        .unwrap()
        .to_str()
        .unwrap()
        .trim_end_matches(['\0', ' '])
        .to_string()
}

#[test]
fn a_structure_set_job_exports_rtstruct_and_seg_that_validate_and_read_back() {
    let (spec, res) = planned("rtstruct.dcm", axis_options(json!("GTV"), json!("Vessel")));
    check_with_tools(
        &spec,
        &res,
        json!({"attributes": {"PatientName": "Doe^Jane", "PatientID": "PID-12345"}}),
    );
}

#[test]
fn a_label_map_job_exports_on_its_slices_with_the_given_frame_of_reference() {
    let mut o = axis_options(json!(1), json!(2));
    o["frame_of_reference_uid"] = json!("1.2.826.0.1.3680043.2.1125.42");
    let (spec, res) = planned("ras_iso.nii.gz", o);
    assert_eq!(
        spec.source.as_ref().unwrap().frame_of_reference_uid,
        "1.2.826.0.1.3680043.2.1125.42"
    );
    check_with_tools(&spec, &res, json!({}));
}

#[test]
fn the_rtstruct_copies_the_source_and_reads_back_through_the_importer() {
    let (spec, res) = planned("rtstruct.dcm", axis_options(json!("GTV"), json!("Vessel")));
    let bytes = export(&spec, &res, ExportFormat::Rtstruct);
    let src_bytes = std::fs::read(data("rtstruct.dcm")).unwrap();
    let (o, s) = (open(&bytes), open(&src_bytes));
    for t in [
        tags::PATIENT_NAME,
        tags::PATIENT_ID,
        tags::STUDY_INSTANCE_UID,
    ] {
        assert_eq!(text(&o, t), text(&s, t), "{t}");
    }
    assert_eq!(text(&o, tags::MODALITY), "RTSTRUCT");
    for t in [tags::SOP_INSTANCE_UID, tags::SERIES_INSTANCE_UID] {
        assert_ne!(text(&o, t), text(&s, t), "{t} must be new");
    }
    assert_eq!(
        text(&o, tags::SOP_INSTANCE_UID),
        derived_uid("rtstruct-instance", b"test-job")
    );
    let src = spec.source.as_ref().unwrap();
    assert_eq!(
        text(&o, tags::FRAME_OF_REFERENCE_UID),
        src.frame_of_reference_uid
    );
    // The problem carries the patient for the export, but its debug form (what a log line
    // would show) does not.
    assert_eq!(src.attributes.get("PatientName"), Some("Doe^Jane"));
    let debug = format!("{spec:?}");
    assert!(
        !debug.contains("Doe") && !debug.contains("PID-12345"),
        "{debug}"
    );

    // The importer reads the export: the planned removal is the job's label 1 (here the
    // planes are the grid's layers, so exactly), and the source's ROIs come back unchanged.
    let p = spec.validate().unwrap();
    let vol = export_labels(&p, &res, None).unwrap();
    let voxel: f64 = vol.spacing.iter().product();
    for (name, label) in [("planned removal", 1u8), ("target left", 2), ("overcut", 3)] {
        let want = vol.labels.iter().filter(|&&l| l == label).count() as f64 * voxel;
        if want == 0.0 {
            continue;
        }
        let back = imaging::import(
            &bytes,
            &ImportOptions::from_value(axis_options(json!(name), json!([]))).unwrap(),
        )
        .unwrap();
        let got = back.import.target_volume;
        assert!((got - want).abs() <= 0.02 * want, "{name}: {got} vs {want}");
    }
    for name in ["GTV", "Vessel"] {
        let again = imaging::import(
            &bytes,
            &ImportOptions::from_value(axis_options(json!(name), json!([]))).unwrap(),
        )
        .unwrap();
        let first = imaging::import(
            &src_bytes,
            &ImportOptions::from_value(axis_options(json!(name), json!([]))).unwrap(),
        )
        .unwrap();
        assert_eq!(again.problem.objective, first.problem.objective, "{name}");
    }
}

#[test]
fn an_oblique_frame_cuts_the_source_planes_at_an_angle() {
    let grid: Vec<f64> = (-12..=12).map(f64::from).collect();
    let o = json!({"target": "GTV",
        "frame": {"origin": [10.0, -20.0, 41.0], "u": [0.8, 0.0, -0.6], "v": [0.0, 1.0, 0.0]},
        "grid": {"x": grid, "y": grid}});
    let (spec, res) = planned("rtstruct.dcm", o);
    let bytes = export(&spec, &res, ExportFormat::Rtstruct);
    let p = spec.validate().unwrap();
    let vol = export_labels(&p, &res, None).unwrap();
    let want =
        vol.labels.iter().filter(|&&l| l == 1).count() as f64 * vol.spacing.iter().product::<f64>();
    let back = imaging::import(
        &bytes,
        &ImportOptions::from_value(json!({"target": "planned removal"})).unwrap(),
    )
    .unwrap();
    let got = back.import.target_volume;
    assert!((got - want).abs() <= 0.15 * want, "{got} vs {want}");
}

#[test]
fn a_problem_not_imported_has_no_dicom_export() {
    let spec = ablation_planner::scenario::problem("tumor-3d").unwrap();
    assert!(imaging::dicom_refusal(&spec).is_some());
    let job = json!({"problem": spec, "planner": {"kind": "nonlinear-opt", "max_rounds": 1}});
    let res = control::plan(&control::parse_job(job).unwrap()).unwrap();
    let p = spec.validate().unwrap();
    let t = chrono::Utc::now();
    for f in [ExportFormat::Rtstruct, ExportFormat::Seg] {
        let e = imaging::export_as(&spec, &p, &res, f, None, b"k", t).unwrap_err();
        assert_eq!(e.errors[0].field, "problem.source", "{e}");
    }
}

#[test]
fn the_cli_writes_rtstruct_and_seg_and_refuses_a_problem_not_imported() {
    use std::io::Write;
    let (spec, res) = planned("rtstruct.dcm", axis_options(json!("GTV"), json!("Vessel")));
    let input = json!({"problem": spec, "result": res}).to_string();
    let dir = tempfile::tempdir().unwrap();
    let run = |format: &str, input: &str, out: &Path| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_ablation-planner"))
            .args(["export", "--format", format, "--out"])
            .arg(out)
            .stdin(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        c.stdin.take().unwrap().write_all(input.as_bytes()).unwrap();
        let o = c.wait_with_output().unwrap();
        (
            o.status.code(),
            String::from_utf8_lossy(&o.stderr).to_string(),
        )
    };
    for (format, modality, what) in [("rtstruct", "RTSTRUCT", "rtstruct"), ("seg", "SEG", "seg")] {
        let out = dir.path().join(format!("{format}.dcm"));
        let (code, err) = run(format, &input, &out);
        assert_eq!(code, Some(0), "{err}");
        let o = open(&std::fs::read(&out).unwrap());
        assert_eq!(text(&o, tags::MODALITY), modality);
        assert_eq!(
            text(&o, tags::SOP_INSTANCE_UID),
            derived_uid(&format!("{what}-instance"), input.as_bytes())
        );
    }
    let scenario = ablation_planner::scenario::problem("tumor-3d").unwrap();
    let job = json!({"problem": scenario, "planner": {"kind": "nonlinear-opt", "max_rounds": 1}});
    let r = control::plan(&control::parse_job(job).unwrap()).unwrap();
    let bad = json!({"problem": scenario, "result": r}).to_string();
    let (code, err) = run("rtstruct", &bad, &dir.path().join("x.dcm"));
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("problem.source"), "{err}");
    let (code, err) = run("dicom", &input, &dir.path().join("y.dcm"));
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("format"), "{err}");
}
