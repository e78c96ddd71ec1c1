//! Untrusted uploads: every bad file or option is refused with an error that says what is
//! wrong (exit status 2 on the CLI), nothing panics, and patient identifiers never come out.

use std::io::Write;
use std::path::PathBuf;
use std::process::Command;

use serde_json::{json, Value};

use ablation_planner::imaging::{self, ErrorKind, ImagingError, ImportOptions, Limits};

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/imaging")
        .join(name)
}

fn bytes(name: &str) -> Vec<u8> {
    std::fs::read(data(name)).unwrap()
}

fn refuse(file: &[u8], opts: Value) -> ImagingError {
    let o = ImportOptions::from_value(opts).unwrap();
    match imaging::import(file, &o) {
        Ok(_) => panic!("accepted"),
        Err(e) => e,
    }
}

fn nifti_opts() -> Value {
    json!({"target": 1, "avoid": 2})
}

fn gzip(b: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(b).unwrap();
    e.finish().unwrap()
}

fn has(e: &ImagingError, field: &str, words: &str) {
    assert!(
        e.errors
            .iter()
            .any(|f| f.field == field && f.message.contains(words)),
        "expected {field}: ...{words}..., got {e}"
    );
}

#[test]
fn files_that_are_not_label_volumes_are_named_as_such() {
    for junk in [
        &b"{\"not\": \"an image\"}"[..],
        b"\x89PNG\r\n\x1a\n0000000000000000",
        b"hello",
    ] {
        let e = refuse(junk, nifti_opts());
        assert_eq!(e.kind, ErrorKind::Unsupported);
        has(&e, "file", "neither a NIfTI-1 label map");
    }
    has(&refuse(b"", nifti_opts()), "file", "empty");
    // A bare DICOM data set that is a CT image, not a structure set: (0008,0060) CS "CT".
    let ct = [0x08, 0x00, 0x60, 0x00, b'C', b'S', 2, 0, b'C', b'T'];
    let e = refuse(&ct, json!({"target": "GTV"}));
    assert_eq!(e.kind, ErrorKind::Unsupported);
    has(&e, "file", "DICOM CT file, not an RT Structure Set");
    // gzip that holds something else.
    let e = refuse(
        &gzip(b"just text, long enough to fill a header or not"),
        nifti_opts(),
    );
    has(&e, "file", "holds no NIfTI-1 header");
}

#[test]
fn nifti2_is_unsupported_and_says_so() {
    let n2 = bytes("nifti2.nii");
    for b in [n2.clone(), gzip(&n2)] {
        let e = refuse(&b, nifti_opts());
        assert_eq!(e.kind, ErrorKind::Unsupported);
        has(&e, "file", "NIfTI-2 is not supported");
    }
    // An ANALYZE header (no magic) and a .hdr/.img pair are refused by name too.
    let mut raw = bytes("ras_iso.nii");
    raw[344..348].copy_from_slice(b"ni1\0");
    has(&refuse(&raw, nifti_opts()), "file", ".hdr/.img pair");
    raw[344..348].copy_from_slice(b"\0\0\0\0");
    has(&refuse(&raw, nifti_opts()), "file", "ANALYZE");
}

#[test]
fn truncated_or_corrupt_gzip_and_truncated_voxels() {
    let gz = bytes("ras_iso.nii.gz");
    for cut in [20, gz.len() / 3, gz.len() / 2, gz.len() - 9, gz.len() - 1] {
        let e = refuse(&gz[..cut], nifti_opts());
        assert_eq!(e.kind, ErrorKind::Corrupt, "cut {cut}: {e}");
        assert!(e.to_string().contains("gzip"), "cut {cut}: {e}");
    }
    // A flipped byte in the deflate stream or the checksum.
    for at in [gz.len() / 2, gz.len() - 6] {
        let mut bad = gz.clone();
        bad[at] ^= 0x5a;
        let e = refuse(&bad, nifti_opts());
        assert_eq!(e.kind, ErrorKind::Corrupt, "at {at}: {e}");
        has(&e, "file", "gzip");
    }
    let raw = bytes("ras_iso.nii");
    let e = refuse(&raw[..raw.len() - 100], nifti_opts());
    assert_eq!(e.kind, ErrorKind::Corrupt);
    has(&e, "file", "truncated: the header needs");
    has(
        &refuse(&raw[..200], nifti_opts()),
        "file",
        "truncated NIfTI-1 header",
    );
}

fn set_dims(h: &mut [u8], dims: [i16; 3], datatype: i16) {
    for (i, d) in dims.iter().enumerate() {
        h[42 + 2 * i..44 + 2 * i].copy_from_slice(&d.to_le_bytes());
    }
    h[70..72].copy_from_slice(&datatype.to_le_bytes());
}

#[test]
fn huge_dimensions_are_refused_before_allocating() {
    let mut raw = bytes("ras_iso.nii");
    // 32000^3 float64 voxels: 262 TB.
    set_dims(&mut raw, [32000, 32000, 32000], 64);
    for b in [raw[..400].to_vec(), gzip(&raw[..400])] {
        let e = refuse(&b, nifti_opts());
        assert_eq!(e.kind, ErrorKind::TooLarge, "{e}");
        has(&e, "file", "more than the 1073741824-byte limit");
    }
    // A gzip bomb: 2 GB of zeros behind a header that claims them, refused from the header.
    let mut head = bytes("ras_iso.nii")[..352].to_vec();
    set_dims(&mut head, [2000, 1000, 1000], 2);
    let e = refuse(&gzip(&head), nifti_opts());
    assert_eq!(e.kind, ErrorKind::TooLarge);
    // The limit is the caller's to set.
    let mut o = ImportOptions::from_value(nifti_opts()).unwrap();
    o.limits = Limits {
        max_image_bytes: 10_000,
    };
    let e = imaging::import(&bytes("ras_iso.nii.gz"), &o).unwrap_err();
    assert_eq!(e.kind, ErrorKind::TooLarge);
    // Nonsense in the other header fields.
    let mut bad = bytes("ras_iso.nii");
    bad[40..42].copy_from_slice(&9i16.to_le_bytes());
    has(&refuse(&bad, nifti_opts()), "file", "dim[0] must be 1..7");
    let mut bad = bytes("ras_iso.nii");
    bad[108..112].copy_from_slice(&f32::NAN.to_le_bytes());
    has(&refuse(&bad, nifti_opts()), "file", "vox_offset");
    let mut bad = bytes("ras_iso.nii");
    bad[70..72].copy_from_slice(&32i16.to_le_bytes());
    has(&refuse(&bad, nifti_opts()), "file", "complex or RGB");
    let mut bad = bytes("ras_iso.nii");
    for at in [280, 296, 312] {
        bad[at..at + 12].copy_from_slice(&[0u8; 12]);
    }
    has(&refuse(&bad, nifti_opts()), "file", "singular");
}

#[test]
fn labels_and_rois_that_are_not_there_list_those_that_are() {
    let e = refuse(&bytes("ras_iso.nii.gz"), json!({"target": [1, 7]}));
    assert_eq!(e.kind, ErrorKind::Invalid);
    has(
        &e,
        "target[1]",
        "label 7 is not in the image; it holds 1 (4169 voxels), 2 (288 voxels), 3 (1144 voxels)",
    );
    let e = refuse(&bytes("ras_iso.nii.gz"), json!({"target": 1, "avoid": [9]}));
    has(&e, "avoid[0]", "label 9 is not in the image");
    let e = refuse(&bytes("ras_iso.nii.gz"), json!({"target": "GTV"}));
    has(&e, "target[0]", "integer labels, not names");
    let e = refuse(&bytes("rtstruct.dcm"), json!({"target": "Tumour"}));
    has(
        &e,
        "target[0]",
        "no ROI named \"Tumour\" in the file; it holds 1 \"GTV\", 2 \"Vessel\", 3 \"Ring\", 4 \"Marker\"",
    );
    let e = refuse(
        &bytes("rtstruct.dcm"),
        json!({"target": "GTV", "avoid": [12]}),
    );
    has(&e, "avoid[0]", "no ROI number 12");
}

#[test]
fn an_empty_target_is_refused() {
    // The frame's z = 0 plane lies below the whole sphere: nothing to remove.
    let frame = json!({"origin": [10.0, -20.0, 10.0], "u": [1.0, 0.0, 0.0], "v": [0.0, 1.0, 0.0]});
    let e = refuse(
        &bytes("ras_iso.nii.gz"),
        json!({"target": 1, "frame": frame}),
    );
    has(&e, "target", "the target is empty on this grid");
    // A grid beside the sphere.
    let grid = json!({"x": [40.0, 41.0], "y": [0.0, 1.0]});
    let e = refuse(
        &bytes("rtstruct.dcm"),
        json!({"target": "GTV", "grid": grid}),
    );
    has(&e, "target", "the target is empty on this grid");
}

#[test]
fn bad_options_name_their_field() {
    let f = bytes("ras_iso.nii.gz");
    let cases = [
        (
            json!({"target": 1, "frame": {"u": [1.0, 0.0, 0.0], "v": [0.5, 0.5, 0.0]}}),
            "frame.v",
            "orthonormal",
        ),
        (
            json!({"target": 1, "frame": {"u": [2.0, 0.0, 0.0], "v": [0.0, 1.0, 0.0]}}),
            "frame.u",
            "unit vector",
        ),
        (
            json!({"target": 1, "frame": {"u": [1.0, 0.0, 0.0]}}),
            "frame",
            "u and v together",
        ),
        (
            json!({"target": 1, "floor_margin": -1.0}),
            "floor_margin",
            "[0, 1000]",
        ),
        (
            json!({"target": [1], "avoid": [1]}),
            "avoid",
            "also a target",
        ),
        (json!({"target": []}), "target", "at least one"),
        (
            json!({"target": 1, "grid": {"x": [0.0, 0.0], "y": [0.0, 1.0]}}),
            "grid.x[1]",
            "strictly increasing",
        ),
        (
            json!({"target": 1, "tissue": {"beta": -1.0, "phi": 1.0}}),
            "tissue.beta",
            "finite number",
        ),
    ];
    for (opts, field, words) in cases {
        let e = refuse(&f, opts);
        assert_eq!(e.kind, ErrorKind::Invalid);
        has(&e, field, words);
    }
    let x: Vec<f64> = (0..1001).map(f64::from).collect();
    let e = refuse(&f, json!({"target": 1, "grid": {"x": x, "y": x}}));
    has(&e, "grid", "more than the 1000000 allowed");
    // Parse errors name the field too.
    let e = ImportOptions::from_value(json!({"target": 1, "colour": "red"})).unwrap_err();
    assert!(e.to_string().contains("colour"), "{e}");
    let e = ImportOptions::from_value(json!({"target": 1.5})).unwrap_err();
    has(&e, "target", "integer or an ROI name");
    let e = ImportOptions::from_value(json!({"avoid": 2})).unwrap_err();
    assert!(e.to_string().contains("target"), "{e}");
}

#[test]
fn a_structure_set_without_closed_contours_is_refused() {
    let e = refuse(&bytes("rtstruct_points.dcm"), json!({"target": "Marker"}));
    has(&e, "file", "no CLOSED_PLANAR contours");
    let e = refuse(
        &bytes("rtstruct.dcm"),
        json!({"target": "GTV", "avoid": "Marker"}),
    );
    has(
        &e,
        "avoid[0]",
        "ROI 4 \"Marker\" has no CLOSED_PLANAR contours (1 POINT, 0 OPEN_PLANAR ignored)",
    );
    // Truncated structure sets are corrupt, not a crash.
    let full = bytes("rtstruct.dcm");
    for cut in [140, 400, full.len() / 2, full.len() - 3] {
        let e = refuse(&full[..cut], json!({"target": "GTV"}));
        assert!(
            matches!(e.kind, ErrorKind::Corrupt | ErrorKind::Invalid),
            "{e}"
        );
    }
}

/// A small deterministic generator for the mutations.
fn lcg(s: &mut u64) -> u64 {
    *s = s
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    *s >> 33
}

#[test]
fn no_mutated_file_panics() {
    let mut seed = 7u64;
    for (name, opts) in [
        ("ras_iso.nii", nifti_opts()),
        ("ras_iso.nii.gz", nifti_opts()),
        ("qform_only.nii.gz", nifti_opts()),
        ("rtstruct.dcm", json!({"target": "GTV", "avoid": "Vessel"})),
        (
            "rtstruct_nometa.dcm",
            json!({"target": "GTV", "avoid": "Vessel"}),
        ),
    ] {
        let o = ImportOptions::from_value(opts).unwrap();
        let orig = bytes(name);
        for round in 0..150 {
            let mut b = orig.clone();
            match round % 3 {
                0 => b.truncate(lcg(&mut seed) as usize % orig.len()),
                1 => {
                    // Flip bytes in the headers, where the lengths and codes are.
                    for _ in 0..4 {
                        let at = lcg(&mut seed) as usize % b.len().min(1024);
                        b[at] = lcg(&mut seed) as u8;
                    }
                }
                _ => {
                    let at = lcg(&mut seed) as usize % b.len();
                    b[at] ^= 1 << (lcg(&mut seed) % 8);
                }
            }
            // Either answer is fine; a panic fails the test.
            let _ = imaging::import(&b, &o);
        }
    }
}

fn cli(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_ablation-planner"))
        .args(args)
        .env("RUST_LOG", "trace")
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn options_file(v: Value) -> tempfile::NamedTempFile {
    let mut f = tempfile::NamedTempFile::new().unwrap();
    f.write_all(v.to_string().as_bytes()).unwrap();
    f
}

#[test]
fn patient_identifiers_never_come_out() {
    let secrets = ["Doe", "Jane", "PID-12345", "19700101"];
    let truncated = tempfile::NamedTempFile::new().unwrap();
    let full = bytes("rtstruct.dcm");
    std::fs::write(truncated.path(), &full[..full.len() / 3]).unwrap();
    let runs = [
        (
            json!({"target": "GTV", "avoid": "Vessel"}),
            data("rtstruct.dcm"),
            0,
        ),
        (json!({"target": "GTV"}), data("rtstruct_nometa.dcm"), 0),
        (json!({"target": "Tumour"}), data("rtstruct.dcm"), 2),
        (json!({"target": "GTV"}), truncated.path().to_path_buf(), 2),
        // The NIfTI header's description names the patient too.
        (json!({"target": 1}), data("ras_iso.nii.gz"), 0),
        (json!({"target": 8}), data("ras_iso.nii.gz"), 2),
    ];
    for (opts, file, code) in runs {
        let o = options_file(opts);
        let (rc, out, err) = cli(&[
            "import",
            "--options",
            o.path().to_str().unwrap(),
            file.to_str().unwrap(),
        ]);
        assert_eq!(rc, code, "{file:?}: {err}");
        // The answer holds them only where the DICOM exports copy them from.
        let out = if code == 0 {
            let mut v: Value = serde_json::from_str(&out).unwrap();
            assert!(v["problem"]["frame"].is_object() && v["import"].is_object());
            if let Some(src) = v["problem"]["source"].as_object_mut() {
                src.remove("attributes");
            }
            v.to_string()
        } else {
            assert!(err.contains("invalid input"), "{err}");
            out
        };
        for s in secrets {
            assert!(
                !out.contains(s) && !err.contains(s),
                "{s} came out of {file:?}"
            );
        }
    }
}

#[test]
fn the_cli_exits_2_on_every_refusal() {
    let o = options_file(json!({"target": 1}));
    let opts = o.path().to_str().unwrap();
    for f in ["nifti2.nii", "rtstruct_points.dcm", "make_fixtures.py"] {
        let (rc, _, err) = cli(&["import", "--options", opts, data(f).to_str().unwrap()]);
        assert_eq!(rc, 2, "{f}: {err}");
        assert!(err.contains("file: "), "{f}: {err}");
    }
    let (rc, _, err) = cli(&["import", "--options", "/nonexistent.json", "x.nii"]);
    assert_eq!(rc, 2);
    assert!(err.contains("cannot read the options file"), "{err}");
    let (rc, _, err) = cli(&["import", "--options", opts, "/nonexistent.nii"]);
    assert_eq!(rc, 2);
    assert!(err.contains("cannot read the image file"), "{err}");
    let bad = options_file(json!({"target": 1, "frame": {"u": [1, 1, 0], "v": [0, 1, 0]}}));
    let (rc, _, err) = cli(&[
        "import",
        "--options",
        bad.path().to_str().unwrap(),
        data("ras_iso.nii.gz").to_str().unwrap(),
    ]);
    assert_eq!(rc, 2);
    assert!(err.contains("frame.u"), "{err}");
}
