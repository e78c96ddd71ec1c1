//! Export of a result as a NIfTI-1 label volume on the planning frame: the affine puts each
//! voxel at its frame point, the labels follow docs/model.md 7, the removed volume matches
//! the metrics, and the CLI writes the same file.

use std::io::{Read, Write};
use std::path::PathBuf;
use std::process::{Command, Stdio};

use serde_json::{json, Value};

use ablation_planner::control::{self, PlanResult};
use ablation_planner::imaging::{self, export, ErrorKind, ImportOptions};
use ablation_planner::model::problem::{from_value, ProblemSpec};

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/imaging")
        .join(name)
}

/// The RAS fixture on a 1 mm grid, planned briefly with the nonlinear planner.
fn planned() -> (ProblemSpec, PlanResult) {
    let grid: Vec<f64> = (-12..=12).map(f64::from).collect();
    let o = ImportOptions::from_value(json!({"target": 1, "avoid": 2,
        "frame": {"origin": [10.0, -20.0, 41.0], "u": [0.6, 0.8, 0.0], "v": [-0.8, 0.6, 0.0]},
        "grid": {"x": grid, "y": grid}}))
    .unwrap();
    let imp = imaging::import(&std::fs::read(data("ras_iso.nii.gz")).unwrap(), &o).unwrap();
    let job =
        json!({"problem": imp.problem, "planner": {"kind": "nonlinear-opt", "max_rounds": 20}});
    let res = control::plan(&control::parse_job(job).unwrap()).unwrap();
    (imp.problem, res)
}

fn gunzip(b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(b)
        .read_to_end(&mut out)
        .unwrap();
    out
}

fn f32_at(h: &[u8], at: usize) -> f64 {
    f64::from(f32::from_le_bytes(h[at..at + 4].try_into().unwrap()))
}

fn i16_at(h: &[u8], at: usize) -> i16 {
    i16::from_le_bytes(h[at..at + 2].try_into().unwrap())
}

#[test]
fn the_affine_puts_every_voxel_at_its_frame_point() {
    let (spec, res) = planned();
    let p = spec.validate().unwrap();
    let frame = p.frame.unwrap();
    let vol = imaging::export_labels(&p, &res, Some(0.4)).unwrap();
    let bytes = gunzip(&imaging::export_nifti_gz(&p, &res, Some(0.4)).unwrap());
    let h = &bytes[..352];
    assert_eq!(i16_at(h, 0), 348);
    assert_eq!(&h[344..348], b"n+1\0");
    assert_eq!(
        (i16_at(h, 252), i16_at(h, 254)),
        (2, 2),
        "qform and sform codes"
    );
    assert_eq!(h[123] & 7, 2, "mm");
    assert_eq!(i16_at(h, 70), 2, "uint8");
    let dims: Vec<usize> = (0..3).map(|i| i16_at(h, 42 + 2 * i) as usize).collect();
    assert_eq!(dims, vol.dims.to_vec());
    assert_eq!(bytes.len(), 352 + dims.iter().product::<usize>());
    assert_eq!(&bytes[352..], &vol.labels[..]);
    // sform rows as written (f32) and the qform rebuilt from its quaternion: both map
    // (i, j, k) to the frame point, in RAS.
    let srow: Vec<[f64; 4]> = (0..3)
        .map(|r| std::array::from_fn(|c| f32_at(h, 280 + 16 * r + 4 * c)))
        .collect();
    let [b, c, d] = [f32_at(h, 256), f32_at(h, 260), f32_at(h, 264)];
    let a = (1.0 - b * b - c * c - d * d).max(0.0).sqrt();
    let rot = [
        [
            a * a + b * b - c * c - d * d,
            2.0 * (b * c - a * d),
            2.0 * (b * d + a * c),
        ],
        [
            2.0 * (b * c + a * d),
            a * a + c * c - b * b - d * d,
            2.0 * (c * d - a * b),
        ],
        [
            2.0 * (b * d - a * c),
            2.0 * (c * d + a * b),
            a * a + d * d - c * c - b * b,
        ],
    ];
    let pix = [f32_at(h, 80), f32_at(h, 84), f32_at(h, 88)];
    let qoff = [f32_at(h, 268), f32_at(h, 272), f32_at(h, 276)];
    let xs = &p.grid.x;
    let ys = p.grid.y.as_ref().unwrap();
    for &(i, j, k) in &[
        (0, 0, 0),
        (24, 0, 3),
        (3, 24, vol.dims[2] - 1),
        (24, 24, 7),
        (11, 5, 2),
    ] {
        let z = vol.z0 + k as f64 * 0.4;
        let lps = frame.to_patient(xs[i], ys[j], z);
        let ras = [-lps[0], -lps[1], lps[2]];
        let ijk = [i as f64, j as f64, k as f64];
        for r in 0..3 {
            let s = srow[r][0] * ijk[0] + srow[r][1] * ijk[1] + srow[r][2] * ijk[2] + srow[r][3];
            let q = (0..3).map(|c| rot[r][c] * pix[c] * ijk[c]).sum::<f64>() + qoff[r];
            assert!(
                (s - ras[r]).abs() < 1e-3,
                "sform ({i},{j},{k}) axis {r}: {s} vs {}",
                ras[r]
            );
            assert!(
                (q - ras[r]).abs() < 1e-3,
                "qform ({i},{j},{k}) axis {r}: {q} vs {}",
                ras[r]
            );
        }
    }
    // The boxes tile [z_min, 0]: the top layer's centre is half a voxel below 0.
    let top = vol.z0 + (vol.dims[2] - 1) as f64 * 0.4;
    assert!((top + 0.2).abs() < 1e-9, "{top}");
}

#[test]
fn the_removed_label_matches_the_metrics() {
    let (spec, res) = planned();
    let p = spec.validate().unwrap();
    assert_eq!(res.metrics.violating_points, 0);
    let vol = imaging::export_labels(&p, &res, None).unwrap();
    assert_eq!(vol.spacing, [1.0, 1.0, 1.0]);
    let voxel = vol.spacing.iter().product::<f64>();
    let count = |l: u8| vol.labels.iter().filter(|&&v| v == l).count() as f64 * voxel;
    let m = &res.metrics;
    let removed = m.original_volume - m.remaining_volume;
    assert!(removed > 0.3 * m.original_volume, "{m:?}");
    for dz in [None, Some(0.25)] {
        let vol = imaging::export_labels(&p, &res, dz).unwrap();
        let voxel = vol.spacing.iter().product::<f64>();
        let label1 = vol.labels.iter().filter(|&&v| v == 1).count() as f64 * voxel;
        assert!(
            (label1 - removed).abs() <= 0.05 * m.original_volume,
            "dz {dz:?}: label 1 {label1} mm^3 vs removed {removed} (original {})",
            m.original_volume
        );
    }
    // Target left and overcut are there too, roughly as the metrics say.
    assert!((count(2) - m.remaining_volume).abs() <= 0.05 * m.original_volume);
    assert!((count(3) - m.overcut_volume).abs() <= 0.05 * m.original_volume);
}

#[test]
fn labels_follow_the_heights_of_each_cell() {
    // 2 x 2 cells; objective -2 everywhere but cell (1, 1), which is outside the target.
    let spec: ProblemSpec = from_value(json!({
        "grid": {"x": [0.0, 1.0], "y": [0.0, 1.0]},
        "objective": [[-2.0, -2.0], [-2.0, 0.0]],
        "tissue": {"beta": 3.0, "phi": 2.0},
        "frame": {"origin": [0.0, 0.0, 0.0], "u": [1.0, 0.0, 0.0], "v": [0.0, 1.0, 0.0]}}))
    .unwrap();
    let p = spec.validate().unwrap();
    let mut res: PlanResult = serde_json::from_value(json!({
        "cuts": [], "points": [], "stats": {"nodes_expanded": 0, "rounds": 0, "runtime_s": 0.0, "stop_reason": "converged"},
        "metrics": serde_json::to_value(ablation_planner::metrics::evaluate(&p, &p.initial_surface(), &p.initial_surface(), 2.0)).unwrap()}))
    .unwrap();
    // Final heights: half removed, exactly done, overcut by 1, cut 1 outside the target.
    res.points = vec![
        [0.0, 0.0, -1.0],
        [1.0, 0.0, -2.0],
        [0.0, 1.0, -3.0],
        [1.0, 1.0, -1.0],
    ];
    let vol = imaging::export_labels(&p, &res, Some(1.0)).unwrap();
    assert_eq!(vol.dims, [2, 2, 3]);
    let col = |i: usize, j: usize| -> Vec<u8> {
        (0..3).map(|k| vol.labels[i + 2 * (j + 2 * k)]).collect()
    };
    // Layers centred at -2.5, -1.5, -0.5.
    assert_eq!(col(0, 0), vec![0, 2, 1]);
    assert_eq!(col(1, 0), vec![0, 1, 1]);
    assert_eq!(col(0, 1), vec![3, 1, 1]);
    assert_eq!(col(1, 1), vec![0, 0, 3]);
}

#[test]
fn export_refuses_what_it_cannot_place() {
    let (spec, res) = planned();
    let p = spec.validate().unwrap();
    let e = |p: &ablation_planner::model::Problem, r: &PlanResult, dz| {
        imaging::export_nifti_gz(p, r, dz).unwrap_err()
    };
    let mut no_frame = p.clone();
    no_frame.frame = None;
    let err = e(&no_frame, &res, None);
    assert_eq!(err.errors[0].field, "problem.frame");
    let mut short = res.clone();
    short.points.pop();
    assert_eq!(e(&p, &short, None).errors[0].field, "result.points");
    let mut bad = res.clone();
    bad.points[3][2] = f64::NAN;
    assert_eq!(e(&p, &bad, None).errors[0].field, "result.points[3]");
    for dz in [0.0, -1.0, f64::INFINITY] {
        assert_eq!(e(&p, &res, Some(dz)).errors[0].field, "dz");
    }
    let err = e(&p, &res, Some(1e-6));
    assert_eq!(
        (err.kind, err.errors[0].field.as_str()),
        (ErrorKind::TooLarge, "dz")
    );
    let two_d: ProblemSpec = from_value(
        json!({"grid": {"x": [0.0, 1.0, 2.0]}, "objective": [0.0, -1.0, 0.0],
        "tissue": {"beta": 3.0, "phi": 2.0},
        "frame": {"origin": [0.0, 0.0, 0.0], "u": [1.0, 0.0, 0.0], "v": [0.0, 1.0, 0.0]}}),
    )
    .unwrap();
    let two_d = two_d.validate().unwrap();
    let mut r2 = res.clone();
    r2.points = vec![[0.0, 0.0, 0.0]; 3];
    assert_eq!(e(&two_d, &r2, None).errors[0].field, "problem.grid.y");
    let mut uneven = p.clone();
    uneven.grid.x[1] += 0.1;
    assert_eq!(e(&uneven, &res, None).errors[0].field, "problem.grid.x");
    let _ = export::LABEL_REMOVED;
}

fn cli(args: &[&str], stdin: &str) -> (i32, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_ablation-planner"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(stdin.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[test]
fn the_cli_exports_what_the_library_does() {
    let (spec, res) = planned();
    let p = spec.validate().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("plan.nii.gz");
    let req = json!({"problem": spec, "result": res}).to_string();
    let (rc, err) = cli(
        &["export", "--out", out.to_str().unwrap(), "--dz", "0.5"],
        &req,
    );
    assert_eq!(rc, 0, "{err}");
    let written = gunzip(&std::fs::read(&out).unwrap());
    assert_eq!(
        written,
        gunzip(&imaging::export_nifti_gz(&p, &res, Some(0.5)).unwrap())
    );
    // Refusals exit 2 and name the field.
    let mut v: Value = serde_json::from_str(&req).unwrap();
    v["problem"].as_object_mut().unwrap().remove("frame");
    let (rc, err) = cli(&["export", "--out", out.to_str().unwrap()], &v.to_string());
    assert_eq!(rc, 2);
    assert!(err.contains("problem.frame"), "{err}");
    let (rc, err) = cli(
        &["export", "--out", out.to_str().unwrap()],
        "{\"problem\": 1}",
    );
    assert_eq!(rc, 2);
    assert!(err.contains("problem"), "{err}");
    // import prints {problem, import} and the problem plans as is.
    let opts = dir.path().join("o.json");
    std::fs::write(
        &opts,
        r#"{"target": "GTV", "avoid": "Vessel", "floor_margin": 1.0}"#,
    )
    .unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_ablation-planner"))
        .args([
            "import",
            "--options",
            opts.to_str().unwrap(),
            data("rtstruct.dcm").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success());
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["import"]["floor_margin"], 1.0);
    assert_eq!(v["import"]["image"]["format"], "rtstruct");
    let spec: ProblemSpec = from_value(v["problem"].clone()).unwrap();
    assert!(spec.validate().unwrap().frame.is_some());
}
