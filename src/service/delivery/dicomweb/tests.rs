use serde_json::json;

use super::*;

#[test]
fn only_dicom_uids_reach_a_url() {
    for good in [
        "1.2.840.10008.5.1.4.1.1.481.3",
        "0",
        "1.0.2",
        "2.25.12345678901234567890",
    ] {
        assert!(check_uid(good).is_ok(), "{good}");
    }
    for bad in [
        "",
        "1..2",
        ".1",
        "1.",
        "1.02",
        "1.2/../../admin",
        "1.2?x=1",
        "1.2 3",
        "１.２",
        &"1".repeat(65),
    ] {
        assert!(check_uid(bad).is_err(), "{bad:?}");
    }
}

#[test]
fn base_urls_must_be_http_with_a_host() {
    assert!(check_base_url("http://127.0.0.1:8042/dicom-web/").is_ok());
    assert!(check_base_url("https://pacs.example/dicomweb").is_ok());
    for bad in [
        "ftp://pacs/x",
        "pacs:8042",
        "http://pacs/dicom-web?x=1",
        "not a url",
        "file:///etc",
    ] {
        assert!(check_base_url(bad).is_err(), "{bad}");
    }
    assert_eq!(
        endpoint("http://h/dicom-web/", "studies").unwrap(),
        "http://h/dicom-web/studies"
    );
    assert_eq!(endpoint("http://h", "series").unwrap(), "http://h/series");
    assert_eq!(
        endpoint("mailto:x", "s").unwrap_err().kind,
        Failure::Request
    );
}

/// The example answer of PS3.18 10.5.3 in DICOM JSON: one stored with a warning, one failed.
fn mixed_answer() -> Value {
    json!({
        "00081190": {"vr": "UR", "Value": ["http://pacs/studies/1.2.3"]},
        "00081198": {"vr": "SQ", "Value": [{
            "00081150": {"vr": "UI", "Value": ["1.2.840.10008.5.1.4.1.1.66.4"]},
            "00081155": {"vr": "UI", "Value": ["1.2.3.4.2"]},
            "00081197": {"vr": "US", "Value": [0xA900]}
        }]},
        "00081199": {"vr": "SQ", "Value": [{
            "00081150": {"vr": "UI", "Value": ["1.2.840.10008.5.1.4.1.1.481.3"]},
            "00081155": {"vr": "UI", "Value": ["1.2.3.4.1"]},
            "00081190": {"vr": "UR", "Value": ["http://pacs/studies/1.2.3/series/1.2.3.4/instances/1.2.3.4.1"]},
            "00081196": {"vr": "US", "Value": [0xB000]}
        }]}
    })
}

#[test]
fn a_stow_answer_names_the_instances_that_failed_and_why() {
    let e = stow_answer(202, &mixed_answer().to_string(), 2).unwrap_err();
    assert_eq!(e.status, Some(202));
    assert_eq!(e.kind, Failure::Status);
    assert_eq!(
        e.reason,
        "1 of 2 instances not stored: 1.2.3.4.2: data set does not match the SOP class (0xA900)"
    );
    assert!(
        e.to_string()
            .starts_with("the PACS answered 202 Accepted: 1 of 2"),
        "{e}"
    );
    // The same sequence in an error status's body (409: every instance failed).
    let mut v = mixed_answer();
    v["00081198"]["Value"][0]["00081197"]["Value"][0] = json!(0x0122);
    assert_eq!(
        error_text(&v.to_string()),
        "1.2.3.4.2: SOP class not supported (0x0122)"
    );
    // A failed item without a reason, and one without a UID.
    let v = json!({"00081198": {"vr": "SQ", "Value": [{"00081197": {"vr": "US", "Value": [0xC000]}}, {"00081155": {"vr": "UI", "Value": ["9.9"]}}]}});
    assert_eq!(
        error_text(&v.to_string()),
        "?: cannot understand (0xC000); 9.9: failed (no reason given)"
    );
}

#[test]
fn a_stow_answer_lists_what_was_stored() {
    let mut v = mixed_answer();
    v.as_object_mut().unwrap().remove("00081198");
    let ok = stow_answer(200, &v.to_string(), 1).unwrap();
    assert_eq!(ok.status, 200);
    assert_eq!(ok.stored.len(), 1);
    assert_eq!(ok.stored[0].sop_instance_uid, "1.2.3.4.1");
    assert!(ok.stored[0]
        .retrieve_url
        .as_deref()
        .unwrap()
        .ends_with("/instances/1.2.3.4.1"));
    assert_eq!(
        ok.stored[0].warning.as_deref(),
        Some("coercion of data elements (0xB000)")
    );
    // Fewer listed than sent, or no JSON at all: not what STOW-RS answers.
    assert_eq!(
        stow_answer(200, &v.to_string(), 2).unwrap_err().kind,
        Failure::Answer
    );
    let e = stow_answer(200, "<html>ok</html>", 1).unwrap_err();
    assert_eq!(e.kind, Failure::Answer);
    assert!(e.reason.contains("not DICOM JSON"), "{e}");
}

#[test]
fn error_bodies_say_what_the_pacs_said_in_one_short_line() {
    let orthanc = json!({"Details": "Accessing an inexistent series with WADO-RS: 1.2.3", "HttpStatus": 404, "Message": "Accessing an inexistent item"});
    assert_eq!(
        error_text(&orthanc.to_string()),
        "Accessing an inexistent item (Accessing an inexistent series with WADO-RS: 1.2.3)"
    );
    // Orthanc's answer to a body that is not DICOM: empty sequences, no reason.
    let empty = json!({"00080005": {"vr": "CS", "Value": ["ISO_IR 100"]}, "00081198": {"vr": "SQ"}, "00081199": {"vr": "SQ"}});
    assert_eq!(
        error_text(&empty.to_string()),
        "no instance was stored (the PACS lists no reason)"
    );
    assert_eq!(error_text(""), "no reason given");
    assert_eq!(
        error_text("  Service\n  Unavailable "),
        "Service Unavailable"
    );
    let long = error_text(&"word ".repeat(500));
    assert_eq!(long.chars().count(), MAX_REASON);
    assert!(long.ends_with("..."));
    let e = DicomWebError::new(Failure::Unreachable, None, "connection refused");
    assert_eq!(
        e.to_string(),
        "the PACS does not answer: connection refused"
    );
    let e = DicomWebError::new(Failure::Status, Some(404), "x");
    assert!(e.is_not_found());
    assert_eq!(e.to_string(), "the PACS answered 404 Not Found: x");
}

#[test]
fn a_wado_answer_gives_its_dicom_parts() {
    let ct = "multipart/related; type=\"application/dicom\"; boundary=b1";
    let body =
        b"--b1\r\nContent-Type: application/dicom\r\n\r\nONE\r\n--b1\r\n\r\nTWO\r\n--b1--\r\n";
    assert_eq!(
        instances(200, ct, body).unwrap(),
        vec![b"ONE".to_vec(), b"TWO".to_vec()]
    );
    let other = b"--b1\r\nContent-Type: application/octet-stream\r\n\r\nONE\r\n--b1--\r\n";
    let e = instances(200, ct, other).unwrap_err();
    assert!(
        e.reason.contains("part 1 is application/octet-stream"),
        "{e}"
    );
    let e = instances(200, "application/dicom+json", b"[]").unwrap_err();
    assert_eq!(e.kind, Failure::Answer);
    assert!(e.reason.contains("not multipart/related"), "{e}");
}

#[test]
fn a_qido_answer_gives_series_uids_and_modalities_only() {
    let answer = json!([
        {"0020000D": {"vr": "UI", "Value": ["1.2"]}, "0020000E": {"vr": "UI", "Value": ["1.2.3"]},
         "00080060": {"vr": "CS", "Value": ["RTSTRUCT"]}, "00201209": {"vr": "IS", "Value": [1]},
         "00100010": {"vr": "PN", "Value": [{"Alphabetic": "Doe^Jane"}]}},
        {"0020000E": {"vr": "UI", "Value": ["1.2.4"]}, "00080060": {"vr": "CS", "Value": ["SEG"]},
         "00201209": {"vr": "IS", "Value": ["2"]}}
    ]);
    let list = series_list(200, answer.to_string().as_bytes(), Some("1.2")).unwrap();
    assert_eq!(
        list,
        vec![
            SeriesInfo {
                study_uid: "1.2".into(),
                series_uid: "1.2.3".into(),
                modality: Some("RTSTRUCT".into()),
                instances: Some(1)
            },
            SeriesInfo {
                study_uid: "1.2".into(),
                series_uid: "1.2.4".into(),
                modality: Some("SEG".into()),
                instances: Some(2)
            },
        ]
    );
    assert!(format!("{list:?}").find("Doe").is_none());
    assert_eq!(series_list(200, b"", None).unwrap(), vec![]);
    assert_eq!(
        series_list(200, b"{}", None).unwrap_err().kind,
        Failure::Answer
    );
}
