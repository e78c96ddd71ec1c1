//! Fuzzing of the parsers (issue 14, item 9). cargo-fuzz needs a nightly toolchain this
//! project does not use, so these are proptest harnesses: each case starts from a valid
//! input (a scenario's problem, a job, an observation, the NIfTI and RTSTRUCT fixtures of
//! tests/data/imaging), mutates it from a seed (fields removed, added, retyped, set to
//! huge, tiny, non-finite-looking or long values; bytes flipped, cut, repeated, header
//! fields set to extremes) and feeds it to the parsing entry point. A case passes when the
//! parser returns, whatever it returns: a panic fails it (proptest catches and shrinks it).
//! Errors are typed by construction; the checks below add that they name something.
//! Bounded by case counts, so the whole file runs in seconds in release.

use std::io::{Read, Write};
use std::path::PathBuf;

use ablation_planner::control::{self, cost};
use ablation_planner::imaging::{self, ImportOptions};
use ablation_planner::model::problem::parse_heights;
use ablation_planner::model::problem::{from_value, ProblemSpec};
use ablation_planner::scenario;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Map, Value};

/// Values that have broken parsers elsewhere: extremes, wrong types, near-numbers.
fn nasty(rng: &mut ChaCha8Rng) -> Value {
    match rng.random_range(0..18) {
        0 => Value::Null,
        1 => json!(true),
        2 => json!(0),
        3 => json!(-1),
        4 => json!(1e308),
        5 => json!(-1e308),
        6 => json!(5e-324),
        7 => json!(u64::MAX),
        8 => json!(i64::MIN),
        9 => json!("NaN"),
        10 => json!("inf"),
        11 => json!("-0"),
        12 => json!("x".repeat(rng.random_range(0..5000))),
        13 => json!([]),
        14 => json!({}),
        15 => {
            // Deep nesting.
            let mut v = json!(1);
            for _ in 0..rng.random_range(1..200) {
                v = json!([v]);
            }
            v
        }
        16 => json!(vec![rng.random_range(-1e3..1e3); rng.random_range(0..3000)]),
        _ => json!(rng.random::<f64>() * 10f64.powi(rng.random_range(-30..30))),
    }
}

/// Every path to a value inside `v` (object keys and array indices).
fn paths(v: &Value, at: &mut Vec<Value>, out: &mut Vec<Vec<Value>>) {
    out.push(at.clone());
    match v {
        Value::Object(m) => {
            for (k, c) in m {
                at.push(json!(k));
                paths(c, at, out);
                at.pop();
            }
        }
        Value::Array(a) => {
            // A few indices of long arrays are enough.
            for i in [0, a.len() / 2, a.len().saturating_sub(1)] {
                if let Some(c) = a.get(i) {
                    at.push(json!(i));
                    paths(c, at, out);
                    at.pop();
                }
            }
        }
        _ => {}
    }
}

fn at_mut<'a>(v: &'a mut Value, path: &[Value]) -> Option<&'a mut Value> {
    let mut cur = v;
    for p in path {
        cur = match p {
            Value::String(k) => cur.get_mut(k.as_str())?,
            Value::Number(n) => cur.get_mut(n.as_u64()? as usize)?,
            _ => return None,
        };
    }
    Some(cur)
}

/// A few random edits of a JSON value.
pub fn mutate_json(base: &Value, seed: u64) -> Value {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut v = base.clone();
    for _ in 0..rng.random_range(1..4) {
        let mut all = Vec::new();
        paths(&v, &mut Vec::new(), &mut all);
        let path = all[rng.random_range(0..all.len())].clone();
        let Some(target) = at_mut(&mut v, &path) else {
            continue;
        };
        match rng.random_range(0..5) {
            // Replace by a nasty value (retype, extreme, long, deep).
            0 | 1 => *target = nasty(&mut rng),
            // Remove a field or an element.
            2 => match target {
                Value::Object(m) if !m.is_empty() => {
                    let k = m.keys().nth(rng.random_range(0..m.len())).cloned();
                    if let Some(k) = k {
                        m.remove(&k);
                    }
                }
                Value::Array(a) if !a.is_empty() => {
                    a.remove(rng.random_range(0..a.len()));
                }
                _ => *target = Value::Null,
            },
            // Add an unknown field, or an element.
            3 => match target {
                Value::Object(m) => {
                    m.insert(format!("extra_{}", rng.random::<u16>()), nasty(&mut rng));
                }
                Value::Array(a) => a.push(nasty(&mut rng)),
                _ => *target = json!({"surprise": nasty(&mut rng)}),
            },
            // Scale a number by a wild factor.
            _ => {
                if let Some(x) = target.as_f64() {
                    let f = 10f64.powi(rng.random_range(-300..300));
                    *target = json!(x * f);
                } else {
                    *target = Value::Object(Map::new());
                }
            }
        }
    }
    v
}

/// A few random edits of bytes: flips, cuts, repeats, insertions, extreme header words.
pub fn mutate_bytes(base: &[u8], seed: u64) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut b = base.to_vec();
    for _ in 0..rng.random_range(1..6) {
        if b.is_empty() {
            b.push(rng.random());
            continue;
        }
        let i = rng.random_range(0..b.len());
        match rng.random_range(0..6) {
            0 => b[i] ^= 1 << rng.random_range(0..8),
            1 => b.truncate(i),
            2 => {
                let j = (i + rng.random_range(1..64)).min(b.len());
                let chunk = b[i..j].to_vec();
                b.splice(i..i, chunk);
            }
            3 => {
                let n = rng.random_range(1..32);
                let junk: Vec<u8> = (0..n).map(|_| rng.random()).collect();
                b.splice(i..i, junk);
            }
            4 => {
                // A header word (the first 512 bytes hold NIfTI's and DICOM's) at an extreme.
                let i = rng.random_range(0..b.len().min(512));
                let word: [u8; 4] = match rng.random_range(0..4) {
                    0 => [0xff; 4],
                    1 => [0x7f, 0xff, 0xff, 0xff],
                    2 => [0; 4],
                    _ => 0x7fc0_0000u32.to_le_bytes(), // NaN as f32
                };
                for (k, w) in word.iter().enumerate() {
                    if let Some(x) = b.get_mut(i + k) {
                        *x = *w;
                    }
                }
            }
            _ => b[i] = rng.random(),
        }
    }
    b
}

fn data(name: &str) -> Vec<u8> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/imaging")
        .join(name);
    std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn gunzip(b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(b).read_to_end(&mut out).unwrap();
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

/// A validation error names at least one field, each with a message.
fn names_something(e: &ablation_planner::model::problem::ValidationError) {
    assert!(!e.errors.is_empty(), "an error without fields");
    assert!(e.errors.iter().all(|f| !f.message.is_empty()), "{e}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn problems_parse_or_say_why(seed in any::<u64>()) {
        let v = mutate_json(&problem_base(), seed);
        match from_value::<ProblemSpec>(v) {
            Ok(spec) => {
                if let Err(e) = spec.validate() {
                    names_something(&e);
                }
            }
            Err(e) => names_something(&e),
        }
    }

    #[test]
    fn jobs_parse_validate_and_size_or_say_why(seed in any::<u64>()) {
        let v = mutate_json(&job_base(), seed);
        match control::parse_job(v) {
            Ok(job) => match job.validate() {
                Ok(valid) => {
                    let e = cost::estimate(&valid);
                    prop_assert!(e.seconds.is_finite() && e.seconds >= 0.0, "{e:?}");
                }
                Err(e) => names_something(&e),
            },
            Err(e) => names_something(&e),
        }
    }

    #[test]
    fn observations_parse_on_the_grid_or_say_why(seed in any::<u64>()) {
        let p = scenario::problem("square-well").unwrap().validate().unwrap();
        let heights = json!({"heights": vec![0.0; p.len()]});
        let v = mutate_json(&heights, seed);
        let h = v.get("heights").cloned().unwrap_or(Value::Null);
        if let Err(e) = parse_heights(&p.grid, &h, "heights") {
            names_something(&e);
        }
        let grid3 = scenario::problem("tumor-3d").unwrap().validate().unwrap();
        let rows = json!(vec![vec![0.0; grid3.grid.nx()]; grid3.grid.ny()]);
        let v = mutate_json(&rows, seed);
        if let Err(e) = parse_heights(&grid3.grid, &v, "heights") {
            names_something(&e);
        }
    }

    #[test]
    fn import_options_parse_or_say_why(seed in any::<u64>()) {
        let v = mutate_json(&import_options(), seed);
        let _ = ImportOptions::from_value(v);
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
