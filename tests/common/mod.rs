//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// The `shared/` folder beside the checkout (the spec, fixtures, reference, peers).
/// `ABLATION_SHARED_DIR` overrides it.
pub fn shared_dir() -> PathBuf {
    if let Ok(d) = std::env::var("ABLATION_SHARED_DIR") {
        return PathBuf::from(d);
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("shared")
}

pub fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * a.abs().max(b.abs()).max(1.0)
}
