//! The HTTP layer: parse the request, call the application, render the answer. Nothing
//! here decides anything about jobs or sessions.
//!
//! - [`routes`]: one router per area (jobs, sessions, catalog, ops), assembled with the
//!   tower-http layers in [`app`]
//! - [`extract`]: path ids and JSON bodies; [`views`]: the JSON shapes and their links
//! - [`sse`]: a job's server-sent events
//! - [`error`]: problem+json, including the mapping of the application's errors
//! - [`access`]: API keys and scopes, rate limits ([`ratelimit`]) and the audit log of the
//!   protected routes;
//!   [`headers`]: security headers on every answer; [`drain`]: a body the answer did not
//!   need is read before the answer goes, so that the client reads it

pub mod access;
pub mod drain;
pub mod error;
pub mod extract;
pub mod headers;
pub mod ratelimit;
pub mod routes;
pub mod sse;
pub mod views;

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{header, HeaderValue, Method};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use tower::{Service, ServiceBuilder};
use tower_http::compression::predicate::{DefaultPredicate, Predicate, SizeAbove};
use tower_http::compression::CompressionLayer;
use tower_http::cors::{AllowOrigin, CorsLayer};
use tower_http::limit::RequestBodyLimitLayer;
use tower_http::trace::TraceLayer;

use super::app::App;
use super::config::Config;
use super::shutdown::Shutdown;

/// What the handlers share: one `Arc`, since axum clones the state of every layer and
/// handler for every request (a clone is one reference count, not four).
#[derive(Clone)]
pub struct ApiState(Arc<Shared>);

/// The contents of [`ApiState`] (its fields read through it: `state.app`).
pub struct Shared {
    pub cfg: Arc<Config>,
    pub app: Arc<App>,
    /// Cancelled when the service begins to shut down (ends SSE streams).
    pub shutdown: Shutdown,
}

impl ApiState {
    pub fn new(cfg: Arc<Config>, app: Arc<App>, shutdown: Shutdown) -> ApiState {
        ApiState(Arc::new(Shared { cfg, app, shutdown }))
    }
}

impl std::ops::Deref for ApiState {
    type Target = Shared;
    fn deref(&self) -> &Shared {
        &self.0
    }
}

/// CORS for the configured origins; none configured, no CORS layer (same origin only).
fn cors(cfg: &Config) -> Result<Option<CorsLayer>, String> {
    if cfg.cors_origins.is_empty() {
        return Ok(None);
    }
    let base = CorsLayer::new()
        .allow_methods([Method::GET, Method::POST, Method::DELETE])
        .allow_headers([
            header::AUTHORIZATION,
            header::CONTENT_TYPE,
            header::HeaderName::from_static("idempotency-key"),
        ])
        .expose_headers([header::LOCATION, header::RETRY_AFTER])
        .max_age(Duration::from_secs(600));
    if cfg.cors_origins.iter().any(|o| o == "*") {
        return Ok(Some(base.allow_origin(AllowOrigin::any())));
    }
    let origins = cfg
        .cors_origins
        .iter()
        .map(|o| HeaderValue::from_str(o).map_err(|_| format!("bad --cors-origin {o:?}")))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Some(base.allow_origin(AllowOrigin::list(origins))))
}

/// The whole application over HTTP: routes, keys and scopes, rate limits, audit, metrics,
/// errors as problem+json, security headers, and the tower-http layers (tracing, CORS,
/// compression, body limit; timeouts per route), as the service `axum::serve` runs.
///
/// The layers that do not need the matched route sit around the router, built once with
/// `ServiceBuilder` (no box between them), and the three answer rules (drain an unread
/// body, problem+json, security headers) are one middleware ([`envelope`]): axum's
/// `Router::layer` would box every layer around every route and clone the whole boxed
/// stack below each `from_fn` middleware for every request, which on the status route
/// (tens of microseconds of CPU in all) was a good part of the work.
pub fn app(
    state: ApiState,
) -> Result<
    impl Service<
            Request,
            Response = Response,
            Error = std::convert::Infallible,
            Future = impl Send + 'static,
        > + Clone
        + Send
        + Sync
        + 'static,
    String,
> {
    let cfg = state.cfg.clone();
    let guarded = Arc::new(access::Guarded {
        state: state.clone(),
        access: access::Access::new(&cfg)?,
    });
    if let Some(limiter) = guarded.access.limiter() {
        tokio::spawn(sweep_buckets(limiter, state.shutdown.clone()));
    }
    let api = routes::protected(&cfg)
        .router
        .route_layer(middleware::from_fn_with_state(guarded, access::guard));
    let router = api
        .merge(routes::open(&cfg).router)
        .fallback(routes::ops::fallback)
        // Inside the router: it counts by the matched route.
        .layer(middleware::from_fn_with_state(state.clone(), track))
        .with_state(state);
    Ok(ServiceBuilder::new()
        .map_response(IntoResponse::into_response)
        .layer(TraceLayer::new_for_http())
        .option_layer(cors(&cfg)?)
        .map_response(IntoResponse::into_response)
        .layer(CompressionLayer::new().compress_when(compress_when()))
        // Inside compression: the page's inline scripts are hashed as written.
        .layer(middleware::from_fn(envelope))
        .layer(RequestBodyLimitLayer::new(cfg.body_limit))
        .layer(DefaultBodyLimit::max(cfg.body_limit))
        .service(router))
}

/// The rules every answer passes, innermost first: the body the handler did not read is
/// read and dropped ([`drain::drain_unread`]), an error that is not problem+json yet is
/// made so ([`error::problemize`]), and the security headers are set
/// ([`headers::security_headers`]).
async fn envelope(req: Request, next: Next) -> Response {
    let api = headers::is_api(req.uri().path());
    let resp = drain::drain_unread(req, next).await;
    let resp = error::problemize(resp).await;
    headers::security_headers(api, resp).await
}

/// Bodies worth gzip: below a kilobyte (a job's status, an error) the encoder's set-up
/// costs more time than the bytes it saves, on the hottest route of all.
fn compress_when() -> impl Predicate {
    DefaultPredicate::new().and(SizeAbove::new(COMPRESS_ABOVE))
}

/// Smallest body compressed, bytes.
pub const COMPRESS_ABOVE: u64 = 1024;

/// Counts every request by its route template (`/v1/jobs/{id}`, not the id).
async fn track(State(state): State<ApiState>, req: Request, next: Next) -> Response {
    // A reference count, not a copy of the path (this runs on every request).
    let route = req.extensions().get::<MatchedPath>().cloned();
    let method = req.method().clone();
    let t0 = Instant::now();
    let resp = next.run(req).await;
    state.app.metrics.record_http(
        method.as_str(),
        route.as_ref().map_or("fallback", MatchedPath::as_str),
        resp.status().as_u16(),
        t0.elapsed(),
    );
    resp
}

/// Drops the rate limiter's full buckets every [`ratelimit::SWEEP_EVERY`], until the
/// shutdown or until the router (and with it the limiter) is gone.
async fn sweep_buckets(limiter: std::sync::Weak<ratelimit::Limiter>, stop: Shutdown) {
    let mut tick = tokio::time::interval(ratelimit::SWEEP_EVERY);
    tick.tick().await;
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = stop.cancelled() => return,
        }
        let Some(l) = limiter.upgrade() else { return };
        l.sweep();
    }
}
