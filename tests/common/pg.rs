//! A throw-away PostgreSQL database per test, on the server `ABLATION_TEST_DATABASE_URL`
//! names (`.ci/run` sets it). Without the variable the PostgreSQL tests say they are
//! skipped and pass, except under `CI=true`, where a missing server fails them: CI must
//! not go green on tests it never ran. Included with `#[path = "common/pg.rs"] mod pg;`.
#![allow(dead_code)]

use postgres::{Client, NoTls};
use uuid::Uuid;

pub const URL_VAR: &str = "ABLATION_TEST_DATABASE_URL";

/// A database made for one test and dropped (with its connections) at the end.
pub struct TestDb {
    pub url: String,
    admin_url: String,
    name: String,
}

/// Whether `CI=true` is set: then a PostgreSQL test without a server fails.
pub fn in_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v.eq_ignore_ascii_case("true"))
}

/// Whether a server is configured; says that `test` is skipped when not, and fails it
/// under `CI=true`.
pub fn available(test: &str) -> bool {
    let set = std::env::var(URL_VAR).is_ok_and(|u| !u.is_empty());
    assert!(
        set || !in_ci(),
        "{test}: {URL_VAR} is not set and CI=true: the PostgreSQL tests must run in CI"
    );
    if !set {
        // Written past the test harness's capture, so that a run shows what it skipped.
        use std::io::Write;
        let _ = writeln!(
            std::io::stderr(),
            "skipped {test}: {URL_VAR} is not set (no PostgreSQL to test against)"
        );
    }
    set
}

/// A fresh database, or None (after saying so) when no server is configured.
pub fn test_db(test: &str) -> Option<TestDb> {
    if !available(test) {
        return None;
    }
    let admin_url = std::env::var(URL_VAR).ok()?;
    let name = format!("ablation_test_{}", Uuid::new_v4().simple());
    // On a thread of its own: the driver's client must not run on an async thread.
    let (a, n) = (admin_url.clone(), name.clone());
    std::thread::spawn(move || {
        let mut c = Client::connect(&a, NoTls)
            .unwrap_or_else(|e| panic!("{URL_VAR}={a}: cannot connect: {e}"));
        c.batch_execute(&format!("CREATE DATABASE {n}")).unwrap();
    })
    .join()
    .unwrap();
    let url = with_database(&admin_url, &name);
    Some(TestDb {
        url,
        admin_url,
        name,
    })
}

/// `url` with its database replaced by `name` (query parameters kept).
fn with_database(url: &str, name: &str) -> String {
    let (base, query) = match url.split_once('?') {
        Some((b, q)) => (b, Some(q)),
        None => (url, None),
    };
    let scheme_end = base.find("://").map_or(0, |i| i + 3);
    let root = match base[scheme_end..].find('/') {
        Some(i) => &base[..scheme_end + i],
        None => base,
    };
    match query {
        Some(q) => format!("{root}/{name}?{q}"),
        None => format!("{root}/{name}"),
    }
}

impl TestDb {
    /// A direct connection, for checks the API does not show.
    pub fn client(&self) -> Client {
        Client::connect(&self.url, NoTls).unwrap()
    }
}

impl Drop for TestDb {
    fn drop(&mut self) {
        let name = self.name.clone();
        let admin = self.admin_url.clone();
        // The driver's client owns a runtime: drop it off any async thread.
        let _ = std::thread::spawn(move || {
            if let Ok(mut c) = Client::connect(&admin, NoTls) {
                let _ = c.batch_execute(&format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"));
            }
        })
        .join();
    }
}
