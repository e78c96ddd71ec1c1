//! Fuzzing of the parsers. cargo-fuzz needs a nightly toolchain this project does not use,
//! so these are proptest harnesses: each case starts from a valid input (a scenario's
//! problem, a job, an observation, the NIfTI and RTSTRUCT fixtures of tests/data/imaging),
//! mutates it from a seed (fields removed, added, retyped, set to huge, tiny,
//! non-finite-looking or long values; bytes flipped, cut, repeated, header fields set to
//! extremes) and feeds it to the parsing entry point. Every case has an outcome to check:
//! success (then the value is usable: a job is sized to a finite estimate), or an error
//! that names the field it is about (empty only when the input as a whole is not an object)
//! with a message. A panic fails it too (proptest catches and shrinks it). Bounded by case
//! counts, so the whole file runs in seconds in release.

use std::io::{Read, Write};
use std::path::PathBuf;

use ablation_planner::control::{self, cost};
use ablation_planner::imaging::{self, ImportOptions};
use ablation_planner::model::problem::parse_heights;
use ablation_planner::model::problem::{from_value, ProblemSpec};
use ablation_planner::scenario;
use mutate::{mutate_bytes, mutate_json};
use proptest::prelude::*;
use serde_json::{json, Value};

#[path = "common/mutate.rs"]
mod mutate;

fn data(name: &str) -> Vec<u8> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/imaging")
        .join(name);
    std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn gunzip(b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(b)
        .read_to_end(&mut out)
        .unwrap();
    out
}

fn gzip(b: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(b).unwrap();
    e.finish().unwrap()
}

fn problem_base() -> Value {
    serde_json::to_value(scenario::problem("square-well").unwrap()).unwrap()
}

fn job_base() -> Value {
    json!({
        "problem": problem_base(),
        "planner": {"kind": "graph-search", "k_f": 2000, "max_rounds": 3, "lambda": 2.0},
        "control": {"mode": "feedback", "plant": {"beta": 2.9, "phi": 1.9, "noise_std": 0.01},
                    "identify": true},
        "seed": 7,
        "deadline_s": 30,
    })
}

fn import_options() -> Value {
    json!({
        "frame": {"origin": [10.0, -20.0, 41.0], "u": [1.0, 0.0, 0.0], "v": [0.0, 1.0, 0.0]},
        "grid": {"x": [-4.0, -2.0, 0.0, 2.0, 4.0], "y": [-4.0, -2.0, 0.0, 2.0, 4.0]},
        "target": [1], "avoid": [2],
    })
}

/// A validation error of `input` names at least one field, each with a message; a field is
/// empty only when `input` is not an object (the error is about the input as a whole).
fn names_something(input: &Value, e: &ablation_planner::model::problem::ValidationError) {
    assert!(!e.errors.is_empty(), "an error without fields");
    assert!(e.errors.iter().all(|f| !f.message.is_empty()), "{e}");
    if input.is_object() {
        assert!(
            e.errors.iter().all(|f| !f.field.is_empty()),
            "an error naming no field for {input}: {e}"
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn problems_parse_or_say_why(seed in any::<u64>()) {
        let v = mutate_json(&problem_base(), seed);
        match from_value::<ProblemSpec>(v.clone()) {
            Ok(spec) => match spec.validate() {
                Ok(p) => prop_assert!(!p.is_empty()),
                Err(e) => names_something(&v, &e),
            },
            Err(e) => names_something(&v, &e),
        }
    }

    #[test]
    fn jobs_parse_validate_and_size_or_say_why(seed in any::<u64>()) {
        let v = mutate_json(&job_base(), seed);
        match control::parse_job(v.clone()) {
            Ok(job) => match job.validate() {
                Ok(valid) => {
                    let e = cost::estimate(&valid);
                    prop_assert!(e.seconds.is_finite() && e.seconds >= 0.0, "{e:?}");
                    prop_assert!(e.memory_bytes > 0, "{e:?}");
                }
                Err(e) => names_something(&v, &e),
            },
            Err(e) => names_something(&v, &e),
        }
    }

    #[test]
    fn observations_parse_on_the_grid_or_say_why(seed in any::<u64>()) {
        let p = scenario::problem("square-well").unwrap().validate().unwrap();
        let heights = json!({"heights": vec![0.0; p.len()]});
        let v = mutate_json(&heights, seed);
        let h = v.get("heights").cloned().unwrap_or(Value::Null);
        match parse_heights(&p.grid, &h, "heights") {
            Ok(z) => prop_assert_eq!(z.len(), p.len()),
            // The field is always under `heights`.
            Err(e) => names_something(&json!({}), &e),
        }
        let grid3 = scenario::problem("tumor-3d").unwrap().validate().unwrap();
        let rows = json!(vec![vec![0.0; grid3.grid.nx()]; grid3.grid.ny()]);
        let v = mutate_json(&rows, seed);
        match parse_heights(&grid3.grid, &v, "heights") {
            Ok(z) => prop_assert_eq!(z.len(), grid3.len()),
            // The field is always under `heights`.
            Err(e) => names_something(&json!({}), &e),
        }
    }

    #[test]
    fn import_options_parse_or_say_why(seed in any::<u64>()) {
        let v = mutate_json(&import_options(), seed);
        match ImportOptions::from_value(v.clone()).and_then(|o| o.check().map(|()| o)) {
            Ok(o) => prop_assert!(!o.target.is_empty(), "{v}"),
            Err(e) => {
                prop_assert!(!e.errors.is_empty(), "an error naming no field for {v}: {e}");
                prop_assert!(e.errors.iter().all(|f| !f.message.is_empty()), "{v}: {e}");
                if v.is_object() {
                    prop_assert!(e.errors.iter().all(|f| !f.field.is_empty()), "{v}: {e}");
                }
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 150, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn nifti_bytes_import_or_say_why(seed in any::<u64>(), which in 0usize..4) {
        let opts = ImportOptions::from_value(import_options()).unwrap();
        let name = ["ras_iso.nii", "lps_aniso.nii.gz", "qform_only.nii.gz", "nifti2.nii"][which];
        let raw = data(name);
        // Mutate what the parser reads: the header and voxels, not only the gzip wrapper.
        let plain = if imaging::nifti::is_gzip(&raw) { gunzip(&raw) } else { raw.clone() };
        let mutated = mutate_bytes(&plain, seed);
        for bytes in [gzip(&mutated), mutated, mutate_bytes(&raw, seed ^ 0x5555)] {
            if let Err(e) = imaging::import(&bytes, &opts) {
                prop_assert!(!e.to_string().is_empty());
            }
        }
    }

    #[test]
    fn rtstruct_bytes_import_or_say_why(seed in any::<u64>(), which in 0usize..3) {
        let mut o = import_options();
        o["target"] = json!(["GTV"]);
        o["avoid"] = json!(["Vessel"]);
        let opts = ImportOptions::from_value(o).unwrap();
        let name = ["rtstruct.dcm", "rtstruct_nometa.dcm", "rtstruct_points.dcm"][which];
        let bytes = mutate_bytes(&data(name), seed);
        if let Err(e) = imaging::import(&bytes, &opts) {
            prop_assert!(!e.to_string().is_empty());
        }
    }
}
