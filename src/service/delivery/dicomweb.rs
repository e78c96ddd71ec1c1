//! A minimal STOW-RS client (DICOM PS3.18 10.5): `POST {base}/studies` with the instances
//! as one `multipart/related; type="application/dicom"` body. The deliverer calls
//! [`stow`]; a fuller client (and WADO-RS for imports) replaces this file.

/// The part boundary: no DICOM file the exports write contains it.
const BOUNDARY: &str = "ablation-planner-stow-boundary-7c1e3f";

/// Stores `instances` (Part 10 files) in the study they name, on the DICOMweb root
/// `base_url`; what the server answered when it is not a 2xx.
pub async fn stow(
    client: &reqwest::Client,
    base_url: &str,
    instances: Vec<Vec<u8>>,
) -> Result<(), String> {
    let url = format!("{}/studies", base_url.trim_end_matches('/'));
    let mut body = Vec::with_capacity(instances.iter().map(Vec::len).sum::<usize>() + 256);
    for i in &instances {
        body.extend_from_slice(
            format!("--{BOUNDARY}\r\nContent-Type: application/dicom\r\n\r\n").as_bytes(),
        );
        body.extend_from_slice(i);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{BOUNDARY}--\r\n").as_bytes());
    let r = client
        .post(&url)
        .header(
            reqwest::header::CONTENT_TYPE,
            format!("multipart/related; type=\"application/dicom\"; boundary={BOUNDARY}"),
        )
        .header(reqwest::header::ACCEPT, "application/dicom+json")
        .body(body)
        .send()
        .await
        .map_err(|e| format!("no answer from {url}: {}", super::chain(&e)))?;
    super::webhook::answer(r).await
}
