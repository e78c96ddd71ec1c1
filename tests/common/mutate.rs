//! Seeded mutators of valid inputs, shared by the fuzz harnesses (tests/fuzz_parsers.rs)
//! and the HTTP mutation test (tests/http_mutation.rs). Included with
//! `#[path = "common/mutate.rs"] mod mutate;`.
#![allow(dead_code)]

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
            let mut picks = vec![0, a.len() / 2, a.len().saturating_sub(1)];
            picks.dedup();
            for i in picks {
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
