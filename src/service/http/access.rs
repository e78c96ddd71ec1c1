//! Who is calling and what they may do: one middleware ([`guard`]) in front of every
//! protected route (the /v1 API and /metrics) that
//!
//! 1. identifies the API key of `Authorization: Bearer KEY` ([`crate::service::keys`]),
//! 2. takes a token from the caller's bucket when `--rate-limit` is set (per key; callers
//!    without a valid key per client address, so guessing keys is limited too; behind a
//!    `--trusted-proxy` the address `X-Forwarded-For` names, see [`super::ratelimit`]):
//!    429 beyond it,
//! 3. answers 401 without a known key and 403 when the key's scope does not allow the call
//!    (GET/HEAD need `read`, anything else `submit`, `/v1/audit` `admin`),
//! 4. hands the handlers the [`Caller`] (whose name a job or session records as
//!    `submitted_by`, and who may manage what), and
//! 5. appends the audit entry of a call that changes something (submit, cancel, create,
//!    step, delete, import), with its status, once the answer is known.
//!
//! Without any key configured the service is open as before: every caller may do
//! everything (the audit log included), and the log records no key name.

use std::net::{IpAddr, SocketAddr};
use std::sync::{Arc, Weak};

use axum::extract::{ConnectInfo, FromRequestParts, MatchedPath, Request, State};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, Method};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use chrono::Utc;

use super::error::ApiError;
use super::ratelimit::{Bucket, Limiter, TrustedProxies};
use super::routes::audit::AUDIT_ROUTE;
use super::ApiState;
use crate::service::app::NewAudit;
use crate::service::config::Config;
use crate::service::keys::{KeyRing, Scope};

/// The keys, the rate limiter and the trusted proxies, built once from the configuration.
pub struct Access {
    keys: KeyRing,
    limiter: Option<Arc<Limiter>>,
    proxies: TrustedProxies,
}

impl Access {
    pub fn new(cfg: &Config) -> Result<Access, String> {
        Ok(Access {
            keys: KeyRing::new(&cfg.api_keys, cfg.api_key.as_deref())?,
            limiter: cfg.rate_limit.map(|n| Arc::new(Limiter::new(n))),
            proxies: TrustedProxies::new(cfg.trusted_proxies.clone()),
        })
    }

    /// The rate limiter, for the timer that sweeps it (which ends once the limiter is gone).
    pub fn limiter(&self) -> Option<Weak<Limiter>> {
        self.limiter.as_ref().map(Arc::downgrade)
    }
}

/// The state of [`guard`]: the handlers' state and the [`Access`] built for it, in one
/// `Arc` (cloned for every request).
pub struct Guarded {
    pub state: ApiState,
    pub access: Access,
}

/// The caller of a protected route, as [`guard`] identified it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    /// The key's name; None when no keys are configured.
    pub name: Option<String>,
    /// The key's scope; None when no keys are configured (everything is allowed).
    pub scope: Option<Scope>,
    pub ip: Option<IpAddr>,
}

impl Caller {
    /// Whether the caller may cancel, delete or step a job or session that the key named
    /// `owner` made: admins may touch anything, a submit key only its own.
    pub fn may_manage(&self, owner: Option<&str>) -> bool {
        match self.scope {
            None | Some(Scope::Admin) => true,
            Some(_) => owner.is_some() && owner == self.name.as_deref(),
        }
    }

    /// [`Caller::may_manage`] as a 403 naming the resource.
    pub fn check_owner(&self, owner: Option<&str>, what: &str, id: &str) -> Result<(), ApiError> {
        if self.may_manage(owner) {
            return Ok(());
        }
        let by = owner.map_or_else(|| "no key".to_string(), |o| format!("the key {o:?}"));
        Err(ApiError::Forbidden(format!(
            "{what} {id} was made by {by}; the key {:?} may change only its own (an admin key may change any)",
            self.name.as_deref().unwrap_or_default()
        )))
    }
}

impl<S: Send + Sync> FromRequestParts<S> for Caller {
    type Rejection = ApiError;

    /// Fails closed: a handler that asks for the caller behind no [`guard`] is a bug.
    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Caller, ApiError> {
        parts
            .extensions
            .get::<Caller>()
            .cloned()
            .ok_or_else(|| ApiError::internal("the route is not behind the access guard"))
    }
}

/// The token of `Authorization: Bearer TOKEN`.
fn bearer(h: &HeaderMap) -> Option<&str> {
    h.get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split_once(' '))
        .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
        .map(|(_, token)| token.trim())
}

/// The scope a call needs.
pub fn required_scope(method: &Method, route: &str) -> Scope {
    if route == AUDIT_ROUTE {
        Scope::Admin
    } else if method == Method::GET || method == Method::HEAD {
        Scope::Read
    } else {
        Scope::Submit
    }
}

/// The audit action of a call, None for a call that changes nothing (reads, simulate).
pub fn audit_action(method: &Method, route: &str) -> Option<&'static str> {
    Some(match (method.as_str(), route) {
        ("POST", "/v1/jobs") => "submit_job",
        ("DELETE", "/v1/jobs/{id}") => "cancel_job",
        ("POST", "/v1/sessions") => "create_session",
        ("DELETE", "/v1/sessions/{id}") => "delete_session",
        ("POST", "/v1/sessions/{id}/observations") => "observe_session",
        ("POST", "/v1/sessions/{id}/advance") => "advance_session",
        ("POST", "/v1/imports") => "import",
        _ => return None,
    })
}

/// Longest target id the audit log keeps (a path segment can be long).
const MAX_TARGET: usize = 128;

/// The id acted on: the `{id}` of the path, else the last segment of a created resource's
/// Location.
fn audit_target(route: &str, path: &str, resp: &Response) -> Option<String> {
    let id = if route.contains("{id}") {
        path.split('/').nth(3).map(str::to_string)
    } else {
        resp.headers()
            .get(header::LOCATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|l| l.rsplit('/').next())
            .map(str::to_string)
    };
    id.map(|mut s| {
        if s.len() > MAX_TARGET {
            let mut end = MAX_TARGET;
            while !s.is_char_boundary(end) {
                end -= 1;
            }
            s.truncate(end);
        }
        s
    })
}

/// The middleware described in the module's comment.
pub async fn guard(State(g): State<Arc<Guarded>>, mut req: Request, next: Next) -> Response {
    let (s, access) = (&g.state, &g.access);
    // A reference count, not a copy of the path: reads (most calls) need no string.
    let matched = req.extensions().get::<MatchedPath>().cloned();
    let route = matched.as_ref().map_or("", MatchedPath::as_str);
    let peer = req
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map(|c| c.0.ip());
    let ip = access.proxies.client(peer, req.headers());
    let method = req.method().clone();
    let key = if access.keys.is_empty() {
        None
    } else {
        bearer(req.headers()).and_then(|t| access.keys.identify(t))
    };
    if let Some(l) = &access.limiter {
        let bucket = match key {
            Some(k) => Bucket::Key(k.name.clone()),
            None => Bucket::Ip(ip),
        };
        if let Err(retry_after_s) = l.take(bucket) {
            s.app.metrics.rate_limited.inc();
            return ApiError::RateLimited {
                limit: l.per_s,
                retry_after_s,
            }
            .into_response();
        }
    }
    if !access.keys.is_empty() && key.is_none() {
        return ApiError::Unauthorized.into_response();
    }
    let caller = Caller {
        name: key.map(|k| k.name.clone()),
        scope: key.map(|k| k.scope),
        ip,
    };
    let action = audit_action(&method, route);
    // Only an audited call needs the path after the handler has taken the request.
    let path = action.map(|_| req.uri().path().to_string());
    let need = required_scope(&method, route);
    let resp = match caller.scope {
        Some(have) if have < need => ApiError::Forbidden(format!(
            "the key {:?} has scope {}; {method} {route} needs {}",
            caller.name.as_deref().unwrap_or_default(),
            have.as_str(),
            need.as_str()
        ))
        .into_response(),
        _ => {
            req.extensions_mut().insert(caller.clone());
            next.run(req).await
        }
    };
    if let (Some(action), Some(path)) = (action, path) {
        let entry = NewAudit {
            at: Utc::now(),
            actor: caller.name,
            client_ip: caller.ip.map(|i| i.to_string()),
            action: action.to_string(),
            target: audit_target(route, &path, &resp),
            status: resp.status().as_u16(),
        };
        // The call has happened either way: a failed write is logged, not the caller's
        // error.
        if let Err(e) = s.app.audit(entry).await {
            tracing::error!(error = %e, action, "appending to the audit log failed");
        }
    }
    resp
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scopes_and_actions_by_route() {
        assert_eq!(required_scope(&Method::GET, "/v1/jobs"), Scope::Read);
        assert_eq!(required_scope(&Method::HEAD, "/metrics"), Scope::Read);
        assert_eq!(required_scope(&Method::POST, "/v1/simulate"), Scope::Submit);
        assert_eq!(
            required_scope(&Method::DELETE, "/v1/jobs/{id}"),
            Scope::Submit
        );
        assert_eq!(required_scope(&Method::GET, AUDIT_ROUTE), Scope::Admin);
        assert_eq!(
            audit_action(&Method::DELETE, "/v1/jobs/{id}"),
            Some("cancel_job")
        );
        assert_eq!(audit_action(&Method::POST, "/v1/simulate"), None);
        assert_eq!(audit_action(&Method::GET, "/v1/jobs/{id}"), None);
    }

    #[test]
    fn only_admins_manage_what_others_made() {
        let c = |name: &str, scope| Caller {
            name: Some(name.into()),
            scope: Some(scope),
            ip: None,
        };
        assert!(c("a", Scope::Submit).may_manage(Some("a")));
        assert!(!c("a", Scope::Submit).may_manage(Some("b")));
        assert!(!c("a", Scope::Submit).may_manage(None));
        assert!(c("root", Scope::Admin).may_manage(Some("b")));
        let open = Caller {
            name: None,
            scope: None,
            ip: None,
        };
        assert!(open.may_manage(Some("b")));
    }
}
