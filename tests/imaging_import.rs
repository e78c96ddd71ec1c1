//! Imaging import against the analytic anatomy of tests/data/imaging (make_fixtures.py): every
//! encoding (RAS, LPS-ordered anisotropic, oblique, qform-only NIfTI; RTSTRUCT with and
//! without file meta), an axis-aligned and an oblique frame, the defaults, the report, and an
//! imported problem planned without a violation.

use std::path::PathBuf;

use serde_json::{json, Value};

use ablation_planner::imaging::{self, ImageInfo, ImportOptions, Imported};

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/imaging")
        .join(name)
}

fn bytes(name: &str) -> Vec<u8> {
    std::fs::read(data(name)).unwrap()
}

fn expected(frame: &str) -> Value {
    serde_json::from_slice(&bytes(&format!("expected_{frame}.json"))).unwrap()
}

fn import(name: &str, opts: Value) -> Imported {
    let o = ImportOptions::from_value(opts).unwrap();
    imaging::import(&bytes(name), &o).unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn rows(v: &Value) -> Vec<Vec<f64>> {
    serde_json::from_value(v.clone()).unwrap()
}

const NIFTI: [&str; 5] = [
    "ras_iso.nii.gz",
    "ras_iso.nii",
    "lps_aniso.nii.gz",
    "oblique.nii.gz",
    "qform_only.nii.gz",
];
const RTSTRUCT: [&str; 2] = ["rtstruct.dcm", "rtstruct_nometa.dcm"];

fn is_dicom(name: &str) -> bool {
    name.ends_with(".dcm")
}

fn options_for(name: &str, exp: &Value) -> Value {
    let mut o = exp["options"].clone();
    if is_dicom(name) {
        o["target"] = json!(["GTV"]);
        o["avoid"] = json!(["Vessel"]);
    } else {
        o["target"] = json!([1]);
        o["avoid"] = json!([2]);
    }
    o
}

/// docs/model.md 7: one voxel diagonal (NIfTI), one slab plus one in-plane pixel (RTSTRUCT:
/// 1 mm slabs, the 1 mm grid standing in for the pixel).
fn tolerance(r: &Imported) -> f64 {
    match &r.import.image {
        ImageInfo::Nifti(n) => n.spacing.iter().map(|s| s * s).sum::<f64>().sqrt(),
        ImageInfo::Rtstruct(s) => s.target[0].slab_thickness + 1.0,
    }
}

/// Distance from each column to the vessel's axis, for the vessel's rim.
fn vessel_distance(exp: &Value, x: f64, y: f64) -> f64 {
    let f = &exp["options"]["frame"];
    let v3 = |v: &Value| -> [f64; 3] { serde_json::from_value(v.clone()).unwrap() };
    let (o, u, v) = (v3(&f["origin"]), v3(&f["u"]), v3(&f["v"]));
    let w = [
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ];
    let a = &exp["anatomy"]["vessel"];
    let (pa, _) = (v3(&a["point"]), v3(&a["direction"]));
    // The vessel runs along x: distance in the (y, z) plane between the column and the axis.
    let p: Vec<f64> = (0..3).map(|i| o[i] + x * u[i] + y * v[i] - pa[i]).collect();
    // Column direction projected on (y, z).
    let (dy, dz) = (w[1], w[2]);
    let n = (dy * dy + dz * dz).sqrt();
    (p[1] * dz - p[2] * dy).abs() / n
}

struct Errors {
    zd: f64,
    zc: f64,
    checked: usize,
}

/// Largest |z_d - analytic| and |z_c - analytic| over the nodes off the rims.
fn errors(name: &str, frame: &str, rim: f64) -> (Errors, f64, Imported) {
    let exp = expected(frame);
    let r = import(name, options_for(name, &exp));
    let tol = tolerance(&r);
    let (zd, zc) = (
        rows(&r.problem.objective),
        rows(r.problem.constraint.as_ref().unwrap()),
    );
    let grid: Vec<f64> = serde_json::from_value(exp["options"]["grid"]["x"].clone()).unwrap();
    let radius = exp["anatomy"]["sphere"]["radius"].as_f64().unwrap();
    let vr = exp["anatomy"]["vessel"]["radius"].as_f64().unwrap();
    let mut e = Errors {
        zd: 0.0,
        zc: 0.0,
        checked: 0,
    };
    for (iy, y) in grid.iter().enumerate() {
        for (ix, x) in grid.iter().enumerate() {
            let rho = exp["rho"][iy][ix].as_f64().unwrap();
            if (rho - radius).abs() < rim || (vessel_distance(&exp, *x, *y) - vr).abs() < rim {
                continue;
            }
            let ad = exp["zd"][iy][ix].as_f64().unwrap();
            let ac = match exp["za"][iy][ix].as_f64() {
                None => ad - 0.5,
                Some(a) => (ad - 0.5).max(a).min(0.0),
            };
            e.zd = e.zd.max((zd[iy][ix] - ad).abs());
            e.zc = e.zc.max((zc[iy][ix] - ac).abs());
            e.checked += 1;
        }
    }
    (e, tol, r)
}

#[test]
fn depths_match_the_analytic_anatomy_in_every_encoding_and_orientation() {
    for frame in ["axis", "oblique"] {
        for name in NIFTI.iter().chain(&RTSTRUCT) {
            // The rim: columns within 3/4 of the tolerance of grazing the sphere or the vessel,
            // where a sub-voxel shift moves the depth by many voxels.
            let (_, tol, _) = errors(name, frame, 0.0);
            let (e, _, _) = errors(name, frame, 0.75 * tol);
            assert!(e.checked > 300, "{name} {frame}: only {} nodes", e.checked);
            assert!(
                e.zd <= tol && e.zc <= tol,
                "{name} {frame}: z_d off by {:.3}, z_c by {:.3} mm, tolerance {tol:.3}",
                e.zd,
                e.zc
            );
        }
    }
}

#[test]
fn depths_agree_with_the_reference_implementation() {
    // reference_*.json: shared/reference/imaging_reference.py on the same options (sampled
    // every 0.02 mm, nearest voxel). The two readings agree to the sampling step on most
    // nodes and within the tolerance on nearly all (they differ where a column runs along
    // voxel faces, and rounding picks the other neighbour).
    for frame in ["axis", "oblique"] {
        for name in NIFTI.iter().skip(1).chain(&RTSTRUCT) {
            let base = name.split('.').next().unwrap();
            let refp: Value =
                serde_json::from_slice(&bytes(&format!("reference_{base}_{frame}.json"))).unwrap();
            let exp = expected(frame);
            let r = import(name, options_for(name, &exp));
            let tol = tolerance(&r);
            let ours = [
                rows(&r.problem.objective),
                rows(r.problem.constraint.as_ref().unwrap()),
            ];
            let theirs = [rows(&refp["objective"]), rows(&refp["constraint"])];
            let (mut close, mut within, mut total, mut worst) = (0usize, 0usize, 0usize, 0.0f64);
            for (a, b) in ours.iter().zip(&theirs) {
                for (ra, rb) in a.iter().zip(b) {
                    for (x, y) in ra.iter().zip(rb) {
                        let d = (x - y).abs();
                        total += 1;
                        close += (d <= 0.03) as usize;
                        within += (d <= tol) as usize;
                        worst = worst.max(d);
                    }
                }
            }
            let frac = close as f64 / total as f64;
            assert!(
                frac > 0.99,
                "{name} {frame}: only {:.1} % of the nodes within 0.03 mm of the reference (worst {worst:.2})",
                100.0 * frac
            );
            let near = within as f64 / total as f64;
            eprintln!(
                "{name} {frame}: {:.1} % within 0.03 mm, {:.1} % within {tol:.2}, worst {worst:.2}",
                100.0 * frac,
                100.0 * near
            );
            assert!(
                near > 0.99,
                "{name} {frame}: only {:.1} % within {tol:.2} mm",
                100.0 * near
            );
        }
    }
}

#[test]
fn the_default_frame_sits_on_the_targets_top_and_the_grid_covers_it() {
    let r = import("ras_iso.nii.gz", json!({"target": 1}));
    let f = r.import.frame;
    // Sphere centre (10, -20, 30), radius 10: voxel boxes reach 40.5 at the top.
    assert!((f.origin[0] - 10.0).abs() < 0.5 && (f.origin[1] + 20.0).abs() < 0.5);
    assert!((f.origin[2] - 40.5).abs() < 1e-9, "{:?}", f.origin);
    assert_eq!((f.u, f.v), ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]));
    let g = &r.import.grid;
    assert_eq!(g.cell, [0.5, 0.5]);
    // Target extent 21 mm (voxel boxes) plus 3 mm each side.
    assert!(
        g.x[0] <= -13.5 && g.x[1] >= 13.5 && g.x[1] - g.x[0] < 28.0,
        "{g:?}"
    );
    assert_eq!(r.problem.frame, Some(f));
    assert!(r.import.warnings.is_empty(), "{:?}", r.import.warnings);
    // Without avoid regions the floor is the objective less the margin everywhere.
    let (zd, zc) = (
        rows(&r.problem.objective),
        rows(r.problem.constraint.as_ref().unwrap()),
    );
    for (a, b) in zd.iter().flatten().zip(zc.iter().flatten()) {
        assert!((b - (a - 0.5)).abs() < 1e-12);
    }
    // The deepest column runs through the centre: 21 voxels of 1 mm.
    let deepest = zd.iter().flatten().copied().fold(0.0, f64::min);
    assert!((deepest + 21.0).abs() < 1e-9, "{deepest}");
}

#[test]
fn volumes_and_the_report() {
    let sphere = 4.0 / 3.0 * std::f64::consts::PI * 1000.0;
    for name in NIFTI.iter().chain(&RTSTRUCT) {
        let opts = if is_dicom(name) {
            json!({"target": "GTV", "avoid": "vessel"})
        } else {
            json!({"target": 1, "avoid": 2})
        };
        let r = import(name, opts);
        let rep = &r.import;
        assert!(
            (rep.target_volume - sphere).abs() < 0.05 * sphere,
            "{name}: target volume {} vs {sphere}",
            rep.target_volume
        );
        // Original volume: the tissue above the sphere's bottom in each column, the frame's
        // top at the sphere's top: a cylinder of radius and height 10 and a half-sphere.
        let cap = std::f64::consts::PI * 1000.0 * (1.0 + 2.0 / 3.0);
        assert!(
            (rep.original_volume - cap).abs() < 0.08 * cap,
            "{name}: original volume {} vs {cap}",
            rep.original_volume
        );
        assert!(rep.unreachable_columns > 50, "{name}: {rep:?}");
        assert!(rep.target_columns > rep.unreachable_columns);
        assert_eq!(rep.floor_margin, 0.5);
        let aniso = rep.warnings.iter().any(|w| w.contains("anisotropic"));
        assert_eq!(
            aniso,
            matches!(*name, "lps_aniso.nii.gz" | "qform_only.nii.gz"),
            "{name}: {:?}",
            rep.warnings
        );
    }
    let r = import("rtstruct.dcm", json!({"target": ["GTV"]}));
    assert!(r.import.warnings.iter().any(|w| w.contains("OPEN_PLANAR")));
    let ImageInfo::Rtstruct(info) = &r.import.image else {
        panic!()
    };
    assert_eq!(
        (info.target[0].planes, info.target[0].slab_thickness),
        (20, 1.0)
    );
}

#[test]
fn rtstruct_with_and_without_file_meta_agree_and_rois_go_by_name_or_number() {
    let a = import("rtstruct.dcm", json!({"target": ["GTV"], "avoid": [2]}));
    let b = import(
        "rtstruct_nometa.dcm",
        json!({"target": [1], "avoid": ["Vessel"]}),
    );
    assert_eq!(a.problem, b.problem);
    let c = import("rtstruct.dcm", json!({"target": "gtv", "avoid": "2"}));
    assert_eq!(a.problem, c.problem);
}

#[test]
fn a_ring_keeps_its_hole() {
    // Ring: a vertical tube at (45, -20), outer radius 6, inner 3, z from 24 to 36.
    let frame = json!({"origin": [45.0, -20.0, 37.0], "u": [1.0, 0.0, 0.0], "v": [0.0, 1.0, 0.0]});
    let grid = json!({"x": [-8.0, -4.5, 0.0, 4.5, 8.0], "y": [0.0, 1.0]});
    for (name, target) in [
        ("rtstruct.dcm", json!("Ring")),
        ("ras_iso.nii.gz", json!(3)),
    ] {
        let r = import(
            name,
            json!({"target": target, "frame": frame, "grid": grid}),
        );
        let zd = rows(&r.problem.objective);
        for row in &zd {
            assert_eq!(row[0], 0.0, "{name}: outside");
            assert_eq!(row[2], 0.0, "{name}: the hole");
            assert_eq!(row[4], 0.0, "{name}: outside");
            for z in [row[1], row[3]] {
                assert!(
                    (z - -13.0).abs() <= 1.0,
                    "{name}: the wall's bottom, got {z}"
                );
            }
        }
    }
}

#[test]
fn an_imported_problem_plans_without_a_violation() {
    // A 1 mm grid keeps the plan short; the vessel makes some target unreachable.
    let exp = expected("axis");
    let mut opts = options_for("ras_iso.nii.gz", &exp);
    opts["grid"] = json!({"x": (-12..=12).map(|i| i as f64).collect::<Vec<_>>(),
                          "y": (-12..=12).map(|i| i as f64).collect::<Vec<_>>()});
    let r = import("ras_iso.nii.gz", opts);
    assert!(r.import.unreachable_columns > 0);
    let job = json!({"problem": r.problem, "planner": {"kind": "nonlinear-opt", "max_rounds": 20}});
    let job = ablation_planner::control::parse_job(job).unwrap();
    let res = ablation_planner::control::plan(&job).unwrap();
    assert_eq!(res.metrics.violating_points, 0);
    assert!(!res.cuts.is_empty());
    assert!(
        res.metrics.remaining_pct < 60.0,
        "remaining {} %",
        res.metrics.remaining_pct
    );
}

#[test]
fn the_report_warns_of_disagreeing_affines_and_a_target_at_the_border() {
    // Move the qform 5 mm: the sform still places the voxels, with a warning.
    let mut raw = bytes("ras_iso.nii");
    let qx = f32::from_le_bytes(raw[268..272].try_into().unwrap()) + 5.0;
    raw[268..272].copy_from_slice(&qx.to_le_bytes());
    let o = ImportOptions::from_value(json!({"target": 1})).unwrap();
    let r = imaging::import(&raw, &o).unwrap();
    assert!(
        r.import
            .warnings
            .iter()
            .any(|w| w.contains("qform and sform disagree")),
        "{:?}",
        r.import.warnings
    );
    assert_eq!(
        r.problem,
        import("ras_iso.nii", json!({"target": 1})).problem
    );
    // With the sform switched off, the qform places them 5 mm over (LPS x is RAS -x).
    raw[254..256].copy_from_slice(&0i16.to_le_bytes());
    let q = imaging::import(&raw, &o).unwrap();
    assert!((q.import.frame.origin[0] - (r.import.frame.origin[0] - 5.0)).abs() < 1e-9);
    // The vessel runs out of the image.
    let v = import("ras_iso.nii.gz", json!({"target": 2}));
    assert!(
        v.import.warnings.iter().any(|w| w.contains("image border")),
        "{:?}",
        v.import.warnings
    );
}

#[test]
fn a_problem_carries_its_frame_and_it_must_be_orthonormal() {
    use ablation_planner::model::problem::{from_value, ProblemSpec};
    let mut v = json!({"grid": {"x": [0.0, 1.0, 2.0]}, "objective": [0.0, -1.0, 0.0],
        "tissue": {"beta": 3.0, "phi": 2.0},
        "frame": {"origin": [1.0, 2.0, 3.0], "u": [0.0, 1.0, 0.0], "v": [-1.0, 0.0, 0.0]}});
    let spec: ProblemSpec = from_value(v.clone()).unwrap();
    let f = spec.validate().unwrap().frame.unwrap();
    assert_eq!(f.w(), [0.0, 0.0, 1.0]);
    assert_eq!(f.to_patient(1.0, 1.0, -1.0), [0.0, 3.0, 2.0]);
    assert_eq!(serde_json::to_value(&spec).unwrap()["frame"], v["frame"]);
    v["frame"]["v"] = json!([0.0, 0.9, 0.1]);
    let e = from_value::<ProblemSpec>(v.clone())
        .unwrap()
        .validate()
        .unwrap_err();
    assert!(e.errors.iter().any(|e| e.field == "frame.v"), "{e}");
    // Absent, it stays absent.
    v.as_object_mut().unwrap().remove("frame");
    let spec: ProblemSpec = from_value(v).unwrap();
    assert!(spec.validate().unwrap().frame.is_none());
    assert!(serde_json::to_value(&spec).unwrap().get("frame").is_none());
}
