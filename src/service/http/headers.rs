//! Security headers over every answer ([`security_headers`], in the envelope of
//! [`super::app`]):
//!
//! - every answer: `X-Content-Type-Options: nosniff`, `Referrer-Policy: no-referrer`,
//!   `X-Frame-Options: DENY`;
//! - the API (`/v1/...`): `Cache-Control: no-store` (plans and patient geometry must not
//!   sit in shared caches);
//! - everything else (the page, static assets, client-side routes, the spec):
//!   `Content-Security-Policy` allowing scripts from this origin only. An HTML answer's
//!   inline `<script>` blocks are allowed by their SHA-256 hashes, computed here from the
//!   page served, so no `'unsafe-inline'` is needed for scripts. Styles may be inline (a
//!   plotting library sets them) and images may be `data:` or `blob:` (plot downloads).

use axum::body::{Body, HttpBody};
use axum::http::{header, HeaderValue};
use axum::response::Response;
use base64::Engine;
use sha2::{Digest, Sha256};

/// The policy without hashes.
pub const CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; \
                       img-src 'self' data: blob:; connect-src 'self'; object-src 'none'; \
                       base-uri 'none'; form-action 'self'; frame-ancestors 'none'";

/// Largest HTML answer whose inline scripts are hashed (a bigger one gets the policy
/// without hashes: its inline scripts do not run).
const MAX_HASHED_HTML: u64 = 2 << 20;

/// The contents of the inline (no `src`) `<script>` elements of a page.
pub fn inline_scripts(html: &str) -> Vec<&str> {
    let lower = html.to_ascii_lowercase();
    let mut out = Vec::new();
    let mut at = 0;
    while let Some(i) = lower[at..].find("<script") {
        let open = at + i;
        let Some(gt) = lower[open..].find('>') else {
            break;
        };
        let body_start = open + gt + 1;
        let Some(end) = lower[body_start..].find("</script") else {
            break;
        };
        let attrs = &lower[open + "<script".len()..open + gt];
        if !attrs.contains("src=") {
            out.push(&html[body_start..body_start + end]);
        }
        at = body_start + end;
    }
    out
}

/// [`CSP`] with `script-src` also allowing the given inline scripts by hash.
pub fn csp_for(scripts: &[&str]) -> String {
    if scripts.is_empty() {
        return CSP.to_string();
    }
    let hashes: Vec<String> = scripts
        .iter()
        .map(|s| {
            let d = Sha256::digest(s.as_bytes());
            format!(
                "'sha256-{}'",
                base64::engine::general_purpose::STANDARD.encode(d)
            )
        })
        .collect();
    CSP.replace(
        "script-src 'self'",
        &format!("script-src 'self' {}", hashes.join(" ")),
    )
}

fn is_html(resp: &Response) -> bool {
    resp.headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.trim_start().to_ascii_lowercase().starts_with("text/html"))
}

/// Whether `path` is the API's (`/v1`): its answers are `no-store`, the others carry the
/// CSP.
pub fn is_api(path: &str) -> bool {
    path.starts_with("/v1/") || path == "/v1"
}

/// The headers described in the module's comment, on the answer to a request to the API
/// ([`is_api`]) or not.
pub async fn security_headers(api: bool, resp: Response) -> Response {
    let mut resp = if !api && is_html(&resp) {
        with_page_csp(resp).await
    } else {
        resp
    };
    let h = resp.headers_mut();
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    if api {
        h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    } else if !h.contains_key(header::CONTENT_SECURITY_POLICY) {
        h.insert(
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(CSP),
        );
    }
    resp
}

/// An HTML answer with the policy that allows its own inline scripts by hash.
async fn with_page_csp(resp: Response) -> Response {
    let small = resp
        .body()
        .size_hint()
        .upper()
        .is_some_and(|n| n <= MAX_HASHED_HTML);
    if !small {
        return resp;
    }
    let (mut parts, body) = resp.into_parts();
    // Within the size hint's bound the whole body is read; a body that breaks its own hint
    // is answered without it rather than cut.
    let bytes = match axum::body::to_bytes(body, MAX_HASHED_HTML as usize).await {
        Ok(b) => b,
        Err(e) => {
            tracing::error!(error = %e, "reading an HTML answer to hash its scripts failed");
            parts.headers.remove(header::CONTENT_LENGTH);
            parts.status = axum::http::StatusCode::INTERNAL_SERVER_ERROR;
            return Response::from_parts(parts, Body::empty());
        }
    };
    let text = String::from_utf8_lossy(&bytes);
    if let Ok(v) = HeaderValue::from_str(&csp_for(&inline_scripts(&text))) {
        parts.headers.insert(header::CONTENT_SECURITY_POLICY, v);
    }
    Response::from_parts(parts, Body::from(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inline_scripts_are_found_and_external_ones_skipped() {
        let page = "<html><SCRIPT src=\"/static/app.js\"></script>\n<script>let a = 1;</script>\
                    <script type=\"module\">b()</Script></html>";
        assert_eq!(inline_scripts(page), vec!["let a = 1;", "b()"]);
        let csp = csp_for(&inline_scripts(page));
        // sha256("let a = 1;") in base64, as `printf %s 'let a = 1;' | sha256sum` gives in hex.
        let want = base64::engine::general_purpose::STANDARD.encode(Sha256::digest(b"let a = 1;"));
        assert!(
            csp.contains(&format!("script-src 'self' 'sha256-{want}' 'sha256-")),
            "{csp}"
        );
        let script_src = csp
            .split(';')
            .find(|d| d.trim().starts_with("script-src"))
            .unwrap();
        assert!(!script_src.contains("unsafe-inline"), "{script_src}");
        assert_eq!(csp_for(&[]), CSP);
    }
}
