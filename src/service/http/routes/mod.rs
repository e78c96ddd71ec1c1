//! The routers, one per area. Every route is added through [`Routes::add`], which also
//! records it in a table: the OpenAPI test compares that table (and the live router) with
//! `openapi/openapi.yaml`.

pub mod audit;
pub mod catalog;
pub mod jobs;
pub mod ops;
pub mod sessions;
pub mod ui;

use std::time::Duration;

use axum::http::StatusCode;
use axum::routing::MethodRouter;
use axum::Router;
use tower_http::timeout::TimeoutLayer;

use super::ApiState;
use crate::service::config::Config;

/// A router and the (method, path) of every route in it.
pub struct Routes {
    pub router: Router<ApiState>,
    pub table: Vec<(&'static str, &'static str)>,
}

impl Routes {
    fn new() -> Routes {
        Routes {
            router: Router::new(),
            table: Vec::new(),
        }
    }

    /// Adds `path` answering `methods` with `mr` (the two must agree; the OpenAPI test
    /// checks them against a live server).
    fn add(
        mut self,
        path: &'static str,
        methods: &[&'static str],
        mr: MethodRouter<ApiState>,
    ) -> Routes {
        self.table.extend(methods.iter().map(|m| (*m, path)));
        self.router = self.router.route(path, mr);
        self
    }

    fn merge(mut self, other: Routes) -> Routes {
        self.table.extend(other.table);
        self.router = self.router.merge(other.router);
        self
    }
}

/// Timeout of a synchronous route: answers 503 (problem+json) when it runs out.
fn timeout(d: Duration) -> TimeoutLayer {
    TimeoutLayer::with_status_code(StatusCode::SERVICE_UNAVAILABLE, d)
}

/// The routes behind the API key.
pub fn protected(cfg: &Config) -> Routes {
    jobs::routes(cfg)
        .merge(sessions::routes(cfg))
        .merge(catalog::routes(cfg))
        .merge(ops::protected(cfg))
        .merge(audit::routes(cfg))
}

/// The routes open without the key.
pub fn open(cfg: &Config) -> Routes {
    ops::open(cfg)
}

/// Every (method, path) the service answers, as the router is built for `cfg`.
pub fn table(cfg: &Config) -> Vec<(&'static str, &'static str)> {
    let mut t = protected(cfg).table;
    t.extend(open(cfg).table);
    t
}
