//! Webhooks per Standard Webhooks (standardwebhooks.com): the body is fixed when the job
//! ends, and every attempt sends it with `webhook-id` (the delivery's id, the same on
//! every retry, for the receiver to drop duplicates), `webhook-timestamp` (unix seconds of
//! this attempt) and `webhook-signature: v1,<base64 HMAC-SHA256(secret, id.timestamp.body)>`.

use base64::prelude::{Engine, BASE64_STANDARD};
use chrono::{DateTime, Utc};
use hmac::{Hmac, KeyInit, Mac};
use serde_json::{json, Value};
use sha2::Sha256;

use super::config::Secret;
use crate::service::app::{ts, Job};
use crate::service::http::views::JobView;
use crate::service::store::{Finish, JobRecord};

/// How much of a receiver's answer `last_error` keeps.
const ERROR_BODY_CHARS: usize = 200;

/// `v1,<base64 HMAC-SHA256(secret, "{id}.{timestamp}.{body}")>`.
pub fn sign(secret: &Secret, id: &str, timestamp: i64, body: &str) -> Result<String, String> {
    let mut mac = Hmac::<Sha256>::new_from_slice(secret.bytes())
        .map_err(|e| format!("the webhook secret does not key HMAC: {e}"))?;
    mac.update(format!("{id}.{timestamp}.").as_bytes());
    mac.update(body.as_bytes());
    Ok(format!(
        "v1,{}",
        BASE64_STANDARD.encode(mac.finalize().into_bytes())
    ))
}

/// The body a job ending with `finish` is announced with: `{type, timestamp, data}`, where
/// `data` is the job's view as `GET /v1/jobs/{id}` shows it (links relative to the
/// server) and, for a job with a plan, the plan's metrics without the histogram, its
/// number of cuts and its stop reason.
pub fn body(rec: &JobRecord, finish: &Finish) -> String {
    let mut ended = rec.clone();
    ended.state = finish.state;
    ended.finished_at = Some(finish.finished_at);
    ended.error = finish.error.clone();
    ended.progress = finish.progress.or(rec.progress);
    ended.owner = None;
    ended.lease_until = None;
    let view = JobView::of(Job::of(&ended, finish.finished_at));
    let mut data = serde_json::to_value(view).unwrap_or_else(|_| json!({ "id": rec.id }));
    if let Some(summary) = finish.result.as_deref().and_then(summary) {
        if let Value::Object(m) = &mut data {
            m.extend(summary);
        }
    }
    json!({
        "type": format!("job.{}", finish.state.as_str()),
        "timestamp": ts(finish.finished_at),
        "data": data,
    })
    .to_string()
}

/// `metrics` (less its histogram), `cuts` (how many) and `stop_reason` of a plan result.
fn summary(result: &str) -> Option<serde_json::Map<String, Value>> {
    let mut r: Value = serde_json::from_str(result).ok()?;
    if !r.is_object() {
        return None;
    }
    let mut out = serde_json::Map::new();
    if let Some(Value::Object(mut m)) = r.get_mut("metrics").map(Value::take) {
        m.remove("histogram");
        out.insert("metrics".into(), Value::Object(m));
    }
    if let Some(cuts) = r["cuts"].as_array() {
        out.insert("cuts".into(), json!(cuts.len()));
    }
    let stop = r.pointer_mut("/stats/stop_reason").map(Value::take);
    out.insert("stop_reason".into(), stop.unwrap_or(Value::Null));
    Some(out)
}

/// POSTs `body` to `url`, signed for this attempt at `now`; what the receiver answered
/// when it is not a 2xx.
pub async fn post(
    client: &reqwest::Client,
    secret: &Secret,
    id: &str,
    url: &str,
    body: &str,
    now: DateTime<Utc>,
    timeout: std::time::Duration,
) -> Result<(), String> {
    let t = now.timestamp();
    let r = client
        .post(url)
        .timeout(timeout)
        .header(reqwest::header::CONTENT_TYPE, "application/json")
        .header("webhook-id", id)
        .header("webhook-timestamp", t.to_string())
        .header("webhook-signature", sign(secret, id, t, body)?)
        .body(body.to_string())
        .send()
        .await
        .map_err(|e| format!("no answer: {}", super::chain(&e)))?;
    answer(r).await
}

/// Ok for a 2xx; otherwise the status and the start of the body.
pub(super) async fn answer(mut r: reqwest::Response) -> Result<(), String> {
    let status = r.status();
    if status.is_success() {
        return Ok(());
    }
    let mut bytes = Vec::new();
    while bytes.len() < 4 * ERROR_BODY_CHARS {
        match r.chunk().await {
            Ok(Some(c)) => bytes.extend_from_slice(&c),
            _ => break,
        }
    }
    let text: String = String::from_utf8_lossy(&bytes)
        .chars()
        .filter(|c| !c.is_control())
        .take(ERROR_BODY_CHARS)
        .collect();
    Err(if text.trim().is_empty() {
        format!("HTTP {status}")
    } else {
        format!("HTTP {status}: {}", text.trim())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signs_as_the_standard_webhooks_reference_does() {
        // The reference libraries' test vector (standard-webhooks, spec/README).
        let secret = Secret::parse("whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw").unwrap();
        let sig = sign(
            &secret,
            "msg_p5jXN8AQM9LWM0D4loKWxJek",
            1614265330,
            r#"{"test": 2432232314}"#,
        )
        .unwrap();
        assert_eq!(sig, "v1,g0hM9SsE+OTPJTGt/tmIKtSyZlE3uFJELVlNIOLJ1OE=");
    }

    #[test]
    fn the_summary_keeps_the_metrics_but_not_the_histogram() {
        let s = summary(
            r#"{"cuts": [{}, {}], "metrics": {"cost": 1.5, "histogram": {"edges": []}},
               "stats": {"stop_reason": "converged"}}"#,
        )
        .unwrap();
        assert_eq!(s["metrics"], json!({"cost": 1.5}));
        assert_eq!(s["cuts"], 2);
        assert_eq!(s["stop_reason"], "converged");
        assert!(summary("not json").is_none());
    }
}
