//! The browser UI: the files of `static/`, built into the binary (rust-embed) so that the
//! service serves them from whatever directory it runs in, with no network access. The page
//! routes answer with the app's `index.html` (the app routes itself in the browser, so
//! every page is deep-linkable); the other files come from the fallback.

use std::collections::HashMap;
use std::path::{Component, Path as FsPath, PathBuf};
use std::sync::{Arc, LazyLock, Mutex};

use axum::extract::State;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use rust_embed::RustEmbed;

use super::Routes;
use crate::service::http::error::ApiError;
use crate::service::http::ApiState;

#[derive(RustEmbed)]
#[folder = "static/"]
struct Assets;

/// The client-side routes of the app; each answers with `index.html`.
pub const PAGES: [&str; 4] = ["/", "/jobs", "/jobs/{id}", "/sessions/{id}"];

/// Smaller files are sent as they are: gzip would save less than its header costs.
const GZIP_MIN_BYTES: usize = 1024;

pub fn routes() -> Routes {
    PAGES
        .iter()
        .fold(Routes::new(), |r, p| r.add(p, &["GET"], get(page)))
}

async fn page(State(s): State<ApiState>, headers: HeaderMap) -> Response {
    match asset(&s, "index.html", &headers).await {
        Some(r) => r,
        None => ApiError::internal("static/index.html is not in the binary").into_response(),
    }
}

/// The file `rel` (a path under `static/`): from `--static-dir` when that directory has it,
/// else from the binary; `None` when neither has it.
pub async fn asset(s: &ApiState, rel: &str, headers: &HeaderMap) -> Option<Response> {
    if let Some(dir) = &s.cfg.static_dir {
        if let Some(path) = under(dir, rel) {
            if let Ok(bytes) = tokio::fs::read(&path).await {
                return Some(plain(rel, bytes));
            }
        }
    }
    let file = Assets::get(rel)?;
    let hash = file.metadata.sha256_hash();
    let etag = format!(
        "\"{}\"",
        hash[..12]
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect::<String>()
    );
    let etag = HeaderValue::from_str(&etag).ok()?;
    let mime = with_charset(file.metadata.mimetype());
    let fresh = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| {
            v.split(',')
                .any(|t| t.trim() == etag.to_str().unwrap_or(""))
        });
    let mut resp = if fresh {
        StatusCode::NOT_MODIFIED.into_response()
    } else if accepts_gzip(headers) && compressible(&mime) && file.data.len() >= GZIP_MIN_BYTES {
        let body = gzipped(rel, file.data.into_owned()).await?;
        let mut r = body.to_vec().into_response();
        r.headers_mut()
            .insert(header::CONTENT_ENCODING, HeaderValue::from_static("gzip"));
        r
    } else {
        file.data.into_owned().into_response()
    };
    let h = resp.headers_mut();
    if let Ok(v) = HeaderValue::from_str(&mime) {
        h.insert(header::CONTENT_TYPE, v);
    }
    h.insert(header::ETAG, etag);
    h.insert(header::VARY, HeaderValue::from_static("accept-encoding"));
    // Revalidate every time: a new binary may carry new files under the same names, and
    // the answer to a matching ETag is an empty 304.
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    Some(resp)
}

/// A file read from `--static-dir` (development: no ETag, never cached).
fn plain(rel: &str, bytes: Vec<u8>) -> Response {
    let mime = with_charset(mime_guess::from_path(rel).first_or_octet_stream().as_ref());
    let mut r = bytes.into_response();
    if let Ok(v) = HeaderValue::from_str(&mime) {
        r.headers_mut().insert(header::CONTENT_TYPE, v);
    }
    r.headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    r
}

/// `dir/rel` when `rel` names a path strictly below `dir` (no `..`, no root).
fn under(dir: &FsPath, rel: &str) -> Option<PathBuf> {
    let rel = FsPath::new(rel);
    rel.components()
        .all(|c| matches!(c, Component::Normal(_)))
        .then(|| dir.join(rel))
}

fn accepts_gzip(h: &HeaderMap) -> bool {
    h.get_all(header::ACCEPT_ENCODING)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|t| {
            let mut parts = t.split(';').map(str::trim);
            let name = parts.next().unwrap_or("");
            let refused = parts.any(|p| p.replace(' ', "") == "q=0");
            (name.eq_ignore_ascii_case("gzip") || name == "*") && !refused
        })
}

/// Text is UTF-8 (the files are): say so rather than leave it to the browser's guess.
fn with_charset(mime: &str) -> String {
    if compressible(mime) && !mime.contains("charset") {
        format!("{mime}; charset=utf-8")
    } else {
        mime.to_string()
    }
}

fn compressible(mime: &str) -> bool {
    mime.starts_with("text/")
        || mime.contains("javascript")
        || mime.contains("json")
        || mime.contains("svg")
}

/// The gzip of an embedded file, made once per process (off the async threads: the
/// plotting library is megabytes) and kept.
async fn gzipped(rel: &str, data: Vec<u8>) -> Option<Arc<[u8]>> {
    static CACHE: LazyLock<Mutex<HashMap<String, Arc<[u8]>>>> = LazyLock::new(Default::default);
    if let Some(z) = CACHE.lock().ok()?.get(rel) {
        return Some(z.clone());
    }
    let z: Arc<[u8]> = tokio::task::spawn_blocking(move || {
        use std::io::Write;
        let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
        e.write_all(&data).ok()?;
        e.finish().ok()
    })
    .await
    .ok()??
    .into();
    CACHE.lock().ok()?.insert(rel.to_string(), z.clone());
    Some(z)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gzip_is_taken_unless_refused() {
        let h = |v: &str| {
            let mut m = HeaderMap::new();
            m.insert(header::ACCEPT_ENCODING, HeaderValue::from_str(v).unwrap());
            m
        };
        assert!(accepts_gzip(&h("gzip, deflate, br")));
        assert!(accepts_gzip(&h("br;q=1.0, gzip;q=0.5")));
        assert!(!accepts_gzip(&h("gzip;q=0, br")));
        assert!(!accepts_gzip(&h("identity")));
        assert!(!accepts_gzip(&HeaderMap::new()));
    }

    #[test]
    fn override_paths_stay_below_the_directory() {
        let d = FsPath::new("/srv/ui");
        assert_eq!(under(d, "app.js"), Some(PathBuf::from("/srv/ui/app.js")));
        assert_eq!(under(d, "../etc/passwd"), None);
        assert_eq!(under(d, "/etc/passwd"), None);
    }

    #[test]
    fn the_app_and_its_plotting_library_are_embedded() {
        for f in [
            "index.html",
            "js/app.js",
            "style.css",
            "vendor/plotly-strict.min.js",
        ] {
            assert!(Assets::get(f).is_some(), "{f} missing from the binary");
        }
    }
}
