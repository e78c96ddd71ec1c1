//! Rebuilds the crate when anything under `static/` changes: the UI is embedded by
//! rust-embed's derive, which lists the files when it expands, so a new or edited file must
//! re-expand it (cargo watches the whole directory for a directory path).
fn main() {
    println!("cargo:rerun-if-changed=static");
}
