//! A DICOMweb client (PS3.18) for the one PACS `--dicomweb-url` names: STOW-RS stores our
//! exports there ([`stow`]), WADO-RS fetches a series from it ([`retrieve_series`]) and
//! QIDO-RS lists series ([`qido_series`]).
//!
//! Every failure is a [`DicomWebError`]: the PACS's HTTP status (none when no answer came)
//! and a short reason fit for a delivery's `last_error` or a 502's detail. Reasons quote
//! what the PACS said about the request (its failed-SOP sequence, its error message), never
//! a data set's attributes: a PACS's QIDO answer carries patient names, and only the
//! attributes named here are read from it. UIDs reach a URL only after [`check_uid`].

mod multipart;

use std::time::Duration;

use reqwest::header::{ACCEPT, CONTENT_TYPE};
use reqwest::{Client, Response, StatusCode};
use serde_json::Value;

pub use multipart::{MultipartError, Part};

/// The media type of a DICOM file (PS3.10) in a DICOMweb message.
pub const DICOM: &str = "application/dicom";
/// What WADO-RS is asked for: the instances as they are, in a multipart/related answer.
pub const ACCEPT_DICOM: &str = "multipart/related; type=\"application/dicom\"";
/// Longest reason kept: a delivery's `last_error` and a problem's detail stay readable.
pub const MAX_REASON: usize = 400;
/// The most a WADO-RS answer may hold unless the caller says otherwise (1 GiB, the
/// imaging import's largest image).
pub const DEFAULT_MAX_RETRIEVE_BYTES: u64 = crate::imaging::DEFAULT_MAX_IMAGE_BYTES;

/// A DICOMweb call that did not do what was asked.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{}", self.describe())]
pub struct DicomWebError {
    /// The PACS's HTTP status; None when no (usable) answer came.
    pub status: Option<u16>,
    pub kind: Failure,
    /// What went wrong, in a line.
    pub reason: String,
}

/// Which part of the exchange failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Failure {
    /// A UID or base URL we will not build a request from; nothing was sent.
    Request,
    /// No answer: refused, reset, timed out, a name that does not resolve.
    Unreachable,
    /// An answer outside 2xx (or a STOW-RS answer that lists failed instances).
    Status,
    /// A 2xx answer that is not what DICOMweb says it must be.
    Answer,
    /// The answer is larger than the caller allows.
    TooLarge,
}

impl DicomWebError {
    fn new(kind: Failure, status: Option<u16>, reason: impl Into<String>) -> Self {
        DicomWebError {
            status,
            kind,
            reason: shorten(&reason.into()),
        }
    }

    /// Whether the PACS answered 404 (a study or series it does not hold).
    pub fn is_not_found(&self) -> bool {
        self.status == Some(404)
    }

    fn describe(&self) -> String {
        match (self.kind, self.status) {
            (Failure::Request, _) => self.reason.clone(),
            (Failure::Unreachable, _) => format!("the PACS does not answer: {}", self.reason),
            (_, Some(s)) => {
                let name = StatusCode::from_u16(s)
                    .ok()
                    .and_then(|c| c.canonical_reason())
                    .unwrap_or("");
                format!("the PACS answered {s} {name}: {}", self.reason)
            }
            (_, None) => format!("the PACS's answer: {}", self.reason),
        }
    }
}

/// One line of at most [`MAX_REASON`] characters.
fn shorten(s: &str) -> String {
    let one: String = s.split_whitespace().collect::<Vec<_>>().join(" ");
    if one.chars().count() <= MAX_REASON {
        return one;
    }
    let mut out: String = one.chars().take(MAX_REASON - 3).collect();
    out.push_str("...");
    out
}

/// Whether `uid` is a DICOM UID (PS3.5 9.1): 1 to 64 characters of digits and dots,
/// components without leading zeros. The only strings put into a DICOMweb URL.
pub fn check_uid(uid: &str) -> Result<(), String> {
    if uid.is_empty() || uid.len() > 64 {
        return Err(format!(
            "a UID is 1 to 64 characters, got {} characters",
            uid.len()
        ));
    }
    for c in uid.split('.') {
        let digits = !c.is_empty() && c.bytes().all(|b| b.is_ascii_digit());
        if !digits || (c.len() > 1 && c.starts_with('0')) {
            return Err(format!(
                "{uid:?} is not a DICOM UID (digits and dots, numbers without leading zeros)"
            ));
        }
    }
    Ok(())
}

fn uid(what: &str, u: &str) -> Result<(), DicomWebError> {
    check_uid(u).map_err(|e| DicomWebError::new(Failure::Request, None, format!("{what}: {e}")))
}

/// Whether `url` can be a DICOMweb root: http or https, with a host, no query or fragment.
pub fn check_base_url(url: &str) -> Result<(), String> {
    let u = reqwest::Url::parse(url).map_err(|e| format!("{url:?} is not a URL: {e}"))?;
    if !matches!(u.scheme(), "http" | "https") {
        return Err(format!("{url:?} must be an http:// or https:// URL"));
    }
    if u.host_str().is_none_or(str::is_empty) {
        return Err(format!("{url:?} names no host"));
    }
    if u.query().is_some() || u.fragment().is_some() {
        return Err(format!("{url:?} must not have a query or fragment"));
    }
    Ok(())
}

fn endpoint(base: &str, path: &str) -> Result<String, DicomWebError> {
    check_base_url(base).map_err(|e| DicomWebError::new(Failure::Request, None, e))?;
    Ok(format!("{}/{path}", base.trim_end_matches('/')))
}

/// A client for DICOMweb calls: a connection within 10 s, a whole exchange within 120 s
/// (a PACS that hangs must not hold a delivery or an import forever).
pub fn client() -> Result<Client, String> {
    Client::builder()
        .connect_timeout(Duration::from_secs(10))
        .timeout(Duration::from_secs(120))
        .user_agent(concat!("ablation-planner/", env!("CARGO_PKG_VERSION")))
        .build()
        .map_err(|e| format!("cannot build the HTTP client: {e}"))
}

/// The PACS a service talks to: its DICOMweb root and one client (one connection pool)
/// for every call to it.
#[derive(Debug, Clone)]
pub struct Pacs {
    /// The DICOMweb root, without a trailing slash.
    pub base_url: String,
    pub client: Client,
}

impl Pacs {
    pub fn new(base_url: &str) -> Result<Pacs, String> {
        check_base_url(base_url)?;
        Ok(Pacs {
            base_url: base_url.trim_end_matches('/').to_string(),
            client: client()?,
        })
    }
}

/// A request that got no answer. reqwest's message names the URL (UIDs, no patient data)
/// and, in its sources, the cause (connection refused, timed out).
fn unreachable(e: reqwest::Error) -> DicomWebError {
    let mut reason = e.to_string();
    let mut src = std::error::Error::source(&e);
    while let Some(s) = src {
        reason.push_str(": ");
        reason.push_str(&s.to_string());
        src = s.source();
    }
    let kind = if e.is_status() {
        Failure::Status
    } else {
        Failure::Unreachable
    };
    DicomWebError::new(kind, e.status().map(|s| s.as_u16()), reason)
}

/// Reads at most `max` bytes of an answer's body.
async fn body(mut r: Response, max: u64) -> Result<Vec<u8>, DicomWebError> {
    let status = r.status().as_u16();
    if r.content_length().is_some_and(|n| n > max) {
        return Err(DicomWebError::new(
            Failure::TooLarge,
            Some(status),
            format!("the answer is larger than {max} bytes"),
        ));
    }
    let mut out = Vec::new();
    while let Some(chunk) = r.chunk().await.map_err(unreachable)? {
        if out.len() as u64 + chunk.len() as u64 > max {
            return Err(DicomWebError::new(
                Failure::TooLarge,
                Some(status),
                format!("the answer is larger than {max} bytes"),
            ));
        }
        out.extend_from_slice(&chunk);
    }
    Ok(out)
}

/// An error answer as a [`DicomWebError`]: the PACS's own message where it gives one
/// (Orthanc's `Message`/`Details`, a DICOM JSON failed-SOP sequence), else the body's
/// first words.
async fn refused(r: Response) -> DicomWebError {
    let status = r.status().as_u16();
    let text = body(r, 64 << 10)
        .await
        .map(|b| String::from_utf8_lossy(&b).into_owned())
        .unwrap_or_default();
    DicomWebError::new(Failure::Status, Some(status), error_text(&text))
}

/// What an error body says, in one short line.
fn error_text(text: &str) -> String {
    shorten(&error_words(text))
}

fn error_words(text: &str) -> String {
    let Ok(v) = serde_json::from_str::<Value>(text) else {
        let t = text.trim();
        return if t.is_empty() {
            "no reason given".into()
        } else {
            t.to_string()
        };
    };
    let failed = failed_sops(&v);
    if !failed.is_empty() {
        return failed.join("; ");
    }
    let field = |k: &str| v.get(k).and_then(Value::as_str).filter(|s| !s.is_empty());
    match (field("Message"), field("Details")) {
        (Some(m), Some(d)) => format!("{m} ({d})"),
        (Some(m), None) | (None, Some(m)) => m.to_string(),
        _ if v.get("00081198").is_some() => {
            "no instance was stored (the PACS lists no reason)".into()
        }
        _ => text.to_string(),
    }
}

const FAILED_SOP_SEQUENCE: &str = "00081198";
const REFERENCED_SOP_SEQUENCE: &str = "00081199";
const REFERENCED_SOP_INSTANCE_UID: &str = "00081155";
const FAILURE_REASON: &str = "00081197";
const WARNING_REASON: &str = "00081196";
const RETRIEVE_URL: &str = "00081190";
const STUDY_INSTANCE_UID: &str = "0020000D";
const SERIES_INSTANCE_UID: &str = "0020000E";
const MODALITY: &str = "00080060";
const SERIES_INSTANCES: &str = "00201209";

/// The first value of attribute `tag` of a DICOM JSON object (PS3.18 F.2).
fn first<'a>(obj: &'a Value, tag: &str) -> Option<&'a Value> {
    obj.get(tag)?.get("Value")?.get(0)
}

fn text_of(obj: &Value, tag: &str) -> Option<String> {
    first(obj, tag).and_then(Value::as_str).map(str::to_string)
}

fn items<'a>(obj: &'a Value, tag: &str) -> &'a [Value] {
    obj.get(tag)
        .and_then(|e| e.get("Value"))
        .and_then(Value::as_array)
        .map_or(&[], Vec::as_slice)
}

/// PS3.4 / PS3.18 status codes of a failed (or warned) instance, in words.
fn failure_meaning(code: u64) -> &'static str {
    match code {
        0x0110 => "processing failure",
        0x0117 => "invalid SOP instance",
        0x0119 => "duplicate SOP instance",
        0x0122 => "SOP class not supported",
        0x0124 => "not authorized",
        0xA700..=0xA7FF => "out of resources",
        0xA900..=0xA9FF => "data set does not match the SOP class",
        0xC122 => "transfer syntax not supported",
        0xC000..=0xCFFF => "cannot understand",
        0xB000 => "coercion of data elements",
        0xB006 => "elements discarded",
        0xB007 => "data set does not match the SOP class (stored anyway)",
        _ => "failed",
    }
}

/// "instance UID: reason (0xCODE)" for every item of the failed-SOP sequence.
fn failed_sops(answer: &Value) -> Vec<String> {
    items(answer, FAILED_SOP_SEQUENCE)
        .iter()
        .map(|it| {
            let uid = text_of(it, REFERENCED_SOP_INSTANCE_UID).unwrap_or_else(|| "?".into());
            match first(it, FAILURE_REASON).and_then(Value::as_u64) {
                Some(c) => format!("{uid}: {} (0x{c:04X})", failure_meaning(c)),
                None => format!("{uid}: failed (no reason given)"),
            }
        })
        .collect()
}

/// An instance the PACS stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredInstance {
    pub sop_instance_uid: String,
    /// Where WADO-RS retrieves it (the PACS's RetrieveURL), when it says.
    pub retrieve_url: Option<String>,
    /// A warning the PACS gave with it (PS3.18 Warning Reason), in words.
    pub warning: Option<String>,
}

/// What a STOW-RS call stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StowOutcome {
    /// The PACS's status: 200, or 202 where it stored with warnings.
    pub status: u16,
    pub stored: Vec<StoredInstance>,
}

/// The STOW-RS answer's referenced-SOP sequence.
fn stored_sops(answer: &Value) -> Vec<StoredInstance> {
    items(answer, REFERENCED_SOP_SEQUENCE)
        .iter()
        .map(|it| StoredInstance {
            sop_instance_uid: text_of(it, REFERENCED_SOP_INSTANCE_UID).unwrap_or_default(),
            retrieve_url: text_of(it, RETRIEVE_URL),
            warning: first(it, WARNING_REASON)
                .and_then(Value::as_u64)
                .map(|c| format!("{} (0x{c:04X})", failure_meaning(c))),
        })
        .collect()
}

/// Reads a STOW-RS answer: every instance stored, or an error naming those that failed.
fn stow_answer(status: u16, text: &str, sent: usize) -> Result<StowOutcome, DicomWebError> {
    let v: Value = serde_json::from_str(text).map_err(|e| {
        DicomWebError::new(
            Failure::Answer,
            Some(status),
            format!("the STOW-RS answer is not DICOM JSON: {e}"),
        )
    })?;
    let failed = failed_sops(&v);
    if !failed.is_empty() {
        return Err(DicomWebError::new(
            Failure::Status,
            Some(status),
            format!(
                "{} of {sent} instances not stored: {}",
                failed.len(),
                failed.join("; ")
            ),
        ));
    }
    let stored = stored_sops(&v);
    if stored.len() != sent {
        return Err(DicomWebError::new(
            Failure::Answer,
            Some(status),
            format!(
                "sent {sent} instances, the PACS lists {} stored",
                stored.len()
            ),
        ));
    }
    Ok(StowOutcome { status, stored })
}

/// STOW-RS: stores `instances` (DICOM files, PS3.10) under `{base_url}/studies` in one
/// request. Every instance stored is `Ok`; a PACS that refuses any (its failed-SOP
/// sequence, or an error status) is an error saying which and why.
pub async fn stow(
    client: &Client,
    base_url: &str,
    instances: Vec<Vec<u8>>,
) -> Result<StowOutcome, DicomWebError> {
    let url = endpoint(base_url, "studies")?;
    if instances.is_empty() {
        return Err(DicomWebError::new(
            Failure::Request,
            None,
            "no instance to store",
        ));
    }
    let sent = instances.len();
    let boundary = multipart::boundary_for(&instances);
    let payload = multipart::write(&boundary, DICOM, &instances);
    drop(instances);
    let r = client
        .post(&url)
        .header(
            CONTENT_TYPE,
            format!("multipart/related; type=\"{DICOM}\"; boundary={boundary}"),
        )
        .header(ACCEPT, "application/dicom+json")
        .body(payload)
        .send()
        .await
        .map_err(unreachable)?;
    let status = r.status();
    if !status.is_success() {
        return Err(refused(r).await);
    }
    let text = body(r, 16 << 20).await?;
    stow_answer(status.as_u16(), &String::from_utf8_lossy(&text), sent)
}

/// WADO-RS: every instance of series `series_uid` in study `study_uid`, as DICOM files.
pub async fn retrieve_series(
    client: &Client,
    base_url: &str,
    study_uid: &str,
    series_uid: &str,
) -> Result<Vec<Vec<u8>>, DicomWebError> {
    retrieve_series_within(
        client,
        base_url,
        study_uid,
        series_uid,
        DEFAULT_MAX_RETRIEVE_BYTES,
    )
    .await
}

/// [`retrieve_series`] refusing an answer over `max_bytes` (read no further than that).
pub async fn retrieve_series_within(
    client: &Client,
    base_url: &str,
    study_uid: &str,
    series_uid: &str,
    max_bytes: u64,
) -> Result<Vec<Vec<u8>>, DicomWebError> {
    uid("study", study_uid)?;
    uid("series", series_uid)?;
    let url = endpoint(
        base_url,
        &format!("studies/{study_uid}/series/{series_uid}"),
    )?;
    let r = client
        .get(&url)
        .header(ACCEPT, ACCEPT_DICOM)
        .send()
        .await
        .map_err(unreachable)?;
    let status = r.status();
    if !status.is_success() {
        return Err(refused(r).await);
    }
    let ct = r
        .headers()
        .get(CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    let bytes = body(r, max_bytes).await?;
    instances(status.as_u16(), &ct, &bytes)
}

/// The DICOM files of a WADO-RS answer.
fn instances(status: u16, ct: &str, bytes: &[u8]) -> Result<Vec<Vec<u8>>, DicomWebError> {
    let bad = |m: String| DicomWebError::new(Failure::Answer, Some(status), m);
    let parts = multipart::parse(ct, bytes).map_err(|e| bad(format!("WADO-RS: {e}")))?;
    parts
        .into_iter()
        .enumerate()
        .map(
            |(i, p)| match p.header("content-type").map(multipart::media_type) {
                Some(t) if t == DICOM => Ok(p.body),
                None => Ok(p.body),
                Some(t) => Err(bad(format!("WADO-RS: part {} is {t}, not {DICOM}", i + 1))),
            },
        )
        .collect()
}

/// A series as QIDO-RS lists it (only these attributes are read from the answer).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SeriesInfo {
    pub study_uid: String,
    pub series_uid: String,
    pub modality: Option<String>,
    /// Number of Series Related Instances, where the PACS gives it.
    pub instances: Option<u64>,
}

/// QIDO-RS: the series of study `study_uid` (every study's when None), only series
/// `series_uid` when given.
pub async fn qido_series(
    client: &Client,
    base_url: &str,
    study_uid: Option<&str>,
    series_uid: Option<&str>,
) -> Result<Vec<SeriesInfo>, DicomWebError> {
    let path = match study_uid {
        Some(s) => {
            uid("study", s)?;
            format!("studies/{s}/series")
        }
        None => "series".to_string(),
    };
    let mut url = endpoint(base_url, &path)?;
    if let Some(s) = series_uid {
        uid("series", s)?;
        url.push_str(&format!("?{SERIES_INSTANCE_UID}={s}"));
    }
    let r = client
        .get(&url)
        .header(ACCEPT, "application/dicom+json")
        .send()
        .await
        .map_err(unreachable)?;
    let status = r.status();
    // PS3.18 10.6.3: 204 is "no match".
    if status == StatusCode::NO_CONTENT {
        return Ok(Vec::new());
    }
    if !status.is_success() {
        return Err(refused(r).await);
    }
    let bytes = body(r, 64 << 20).await?;
    series_list(status.as_u16(), &bytes, study_uid)
}

fn series_list(
    status: u16,
    bytes: &[u8],
    study_uid: Option<&str>,
) -> Result<Vec<SeriesInfo>, DicomWebError> {
    if bytes.iter().all(u8::is_ascii_whitespace) {
        return Ok(Vec::new());
    }
    let v: Value = serde_json::from_slice(bytes).map_err(|e| {
        DicomWebError::new(
            Failure::Answer,
            Some(status),
            format!("the QIDO-RS answer is not DICOM JSON: {e}"),
        )
    })?;
    let list = v.as_array().ok_or_else(|| {
        DicomWebError::new(
            Failure::Answer,
            Some(status),
            "the QIDO-RS answer is not a list",
        )
    })?;
    Ok(list
        .iter()
        .map(|s| SeriesInfo {
            study_uid: text_of(s, STUDY_INSTANCE_UID)
                .or_else(|| study_uid.map(str::to_string))
                .unwrap_or_default(),
            series_uid: text_of(s, SERIES_INSTANCE_UID).unwrap_or_default(),
            modality: text_of(s, MODALITY),
            instances: first(s, SERIES_INSTANCES).and_then(|n| {
                n.as_u64()
                    .or_else(|| n.as_str().and_then(|t| t.trim().parse().ok()))
            }),
        })
        .collect())
}

#[cfg(test)]
#[path = "dicomweb/tests.rs"]
mod tests;
