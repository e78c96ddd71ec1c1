use super::*;

const CT: &str = "multipart/related; type=\"application/dicom\"; boundary=XyZ";

#[test]
fn parameters_are_read_quoted_or_not_and_in_any_case() {
    assert_eq!(parameter(CT, "boundary").as_deref(), Some("XyZ"));
    assert_eq!(parameter(CT, "type").as_deref(), Some("application/dicom"));
    assert_eq!(parameter(CT, "start"), None);
    // A quoted boundary may hold `;` and `=`; the name is case-insensitive.
    let q = r#"multipart/related; BOUNDARY="a;b=c"; type=application/dicom"#;
    assert_eq!(parameter(q, "boundary").as_deref(), Some("a;b=c"));
    assert_eq!(parameter(q, "type").as_deref(), Some("application/dicom"));
    assert_eq!(
        parameter(r#"multipart/related; boundary="a\"b""#, "boundary").as_deref(),
        Some("a\"b")
    );
    // An unterminated quote is no value.
    assert_eq!(
        parameter(r#"multipart/related; boundary="abc"#, "boundary"),
        None
    );
    assert_eq!(parameter("multipart/related", "boundary"), None);
    assert_eq!(
        media_type(" Multipart/Related ; boundary=x"),
        "multipart/related"
    );
}

#[test]
fn a_written_message_parses_back_to_its_bodies() {
    let bodies = vec![
        b"DICM first\r\n--not-the-boundary\r\n".to_vec(),
        Vec::new(),
        (0..=255u8).collect::<Vec<u8>>(),
    ];
    let b = boundary_for(&bodies);
    let msg = write(&b, "application/dicom", &bodies);
    let ct = format!("multipart/related; type=\"application/dicom\"; boundary={b}");
    let parts = parse(&ct, &msg).unwrap();
    assert_eq!(parts.len(), 3);
    for (p, want) in parts.iter().zip(&bodies) {
        assert_eq!(&p.body, want);
        assert_eq!(p.header("content-type"), Some("application/dicom"));
    }
}

#[test]
fn orthanc_style_answers_parse_with_preamble_padding_and_epilogue() {
    // Headers of any case, transport padding after a boundary, a preamble and an epilogue.
    let msg = b"this is a preamble\r\n--XyZ  \r\nContent-Type: application/dicom\r\n\
        CONTENT-LENGTH: 4\r\nMIME-Version: 1.0\r\n\r\nab\r\n\r\n--XyZ\r\n\
        Content-Type: application/dicom\r\n\r\nsecond--XyZ-not-a-delimiter\r\n--XyZ--\r\nepilogue";
    let parts = parse(CT, msg).unwrap();
    assert_eq!(parts.len(), 2);
    assert_eq!(parts[0].body, b"ab\r\n");
    assert_eq!(parts[0].header("content-length"), Some("4"));
    assert_eq!(parts[0].header("mime-version"), Some("1.0"));
    assert_eq!(parts[1].body, b"second--XyZ-not-a-delimiter");
}

#[test]
fn bare_line_feeds_are_accepted() {
    let msg = b"--XyZ\nContent-Type: application/dicom\n\nbody one\n--XyZ\n\nbody two\n--XyZ--\n";
    let parts = parse(CT, msg).unwrap();
    assert_eq!(parts.len(), 2);
    assert_eq!(parts[0].body, b"body one");
    assert!(parts[1].headers.is_empty());
    assert_eq!(parts[1].body, b"body two");
}

#[test]
fn an_empty_message_has_no_parts_and_an_empty_part_is_empty() {
    assert_eq!(parse(CT, b"--XyZ--\r\n").unwrap(), vec![]);
    let parts = parse(CT, b"--XyZ\r\n\r\n--XyZ--").unwrap();
    assert_eq!(parts.len(), 1);
    assert!(parts[0].headers.is_empty() && parts[0].body.is_empty());
}

#[test]
fn broken_messages_are_refused_with_a_reason() {
    let err = |ct: &str, body: &[u8]| parse(ct, body).unwrap_err().0;
    assert!(err("application/dicom+json", b"[]").contains("not multipart/related"));
    assert!(err("multipart/related; type=x", b"--a--").contains("no boundary"));
    assert!(err("multipart/related; boundary=\"bad boundary \"", b"").contains("not a valid"));
    let long = format!("multipart/related; boundary={}", "b".repeat(71));
    assert!(err(&long, b"").contains("not a valid"));
    assert!(err(CT, b"no delimiter here").contains("never occurs"));
    // Cut short: the last part has no closing boundary.
    let cut = b"--XyZ\r\nContent-Type: application/dicom\r\n\r\nDICM and then noth";
    assert!(err(CT, cut).contains("no closing boundary"));
    assert!(err(CT, b"--XyZ garbage\r\n\r\n--XyZ--").contains("line break"));
    assert!(err(CT, b"--XyZ\r\nno colon here\r\n\r\nx\r\n--XyZ--").contains("colon"));
    assert!(err(CT, b"--XyZ\r\nA: \xff\r\n\r\nx\r\n--XyZ--").contains("not text"));
}

#[test]
fn a_boundary_is_never_one_a_body_contains() {
    let b = boundary_for(&[]);
    assert!(check_boundary(&b).is_ok(), "{b}");
    let body = format!("xx--{b}yy").into_bytes();
    let b2 = boundary_for(std::slice::from_ref(&body));
    assert_ne!(b, b2);
    assert!(find(&body, b2.as_bytes(), 0).is_none());
    assert_eq!(find(b"aab", b"ab", 0), Some(1));
    assert_eq!(find(b"ab", b"abc", 0), None);
    assert_eq!(find(b"ab", b"b", 3), None);
}
