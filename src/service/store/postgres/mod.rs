//! The shared store: PostgreSQL, for N instances behind a load balancer (the River / Oban
//! shape: the queue is a table, the claim `FOR UPDATE SKIP LOCKED`).
//!
//! The driver is async: tokio-postgres behind a deadpool pool, on a small tokio runtime
//! that the store owns, so that it neither depends on nor blocks the service's runtime. The
//! store's traits are synchronous (the planner threads call them): each method hands its
//! future to that runtime and waits for the answer on the calling thread, which is a
//! blocking one (a worker, or `spawn_blocking`).
//!
//! Wake-ups travel by `LISTEN` / `NOTIFY` on the channel `ablation_jobs` (see [`listen`]):
//! a submission, a hand-back or a recovery sends `queued`, a cancel of a running job
//! `cancel:ID`, a claim or a finish `changed:ID`, an enqueued delivery `delivery`, each in
//! the statement (and so the commit) that makes the change. Polling stays as the safety net for a notification missed while
//! a listener reconnects.
//!
//! TLS is rustls, set by the URL's `sslmode` and `sslrootcert` as libpq reads them (see
//! [`tls`]).
//!
//! The schema is brought up to date at start-up by the shared numbered migrations in one
//! transaction under a transaction-level advisory lock, so that instances starting at once
//! migrate one after the other. Every transition is one guarded statement (`WHERE state =
//! 'running' AND owner = $2`), so a stale owner's late write matches no row. Timestamps are
//! written with millisecond precision, as SQLite's text holds them, so that both backends
//! give the same records.

mod jobs;
mod listen;
mod outbox;
mod sessions;
mod tls;

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use chrono::{DateTime, SubsecRound, Utc};
use deadpool_postgres::{Manager, ManagerConfig, Object, Pool, RecyclingMethod};
use tokio_postgres::error::SqlState;
use tokio_postgres::types::Type;
use tokio_postgres::Row;

use super::migrations::{self, Legacy};
use super::rows::Columns;
use super::{ts, Backend, Store, StoreError, StoreResult};
pub use tls::TlsMode;

/// The advisory lock the migration holds ("ablation" in ASCII).
const MIGRATION_LOCK: i64 = 0x61_62_6c_61_74_69_6f_6e;
/// The channel of the queue's wake-ups.
pub(super) const CHANNEL: &str = "ablation_jobs";

/// A pool of connections to one PostgreSQL database, and the runtime that drives them.
pub struct PostgresStore {
    /// Taken in `drop`, and shut down without waiting (a runtime may not be dropped from
    /// an async thread, where the last handle to a store may go).
    rt: Option<tokio::runtime::Runtime>,
    pool: Pool,
    listener: Arc<listen::Listener>,
}

/// The store's error for a driver error, with the server's message when there is one.
pub(super) fn pg(e: tokio_postgres::Error) -> StoreError {
    match e.as_db_error() {
        Some(db) => {
            StoreError::Backend(format!("postgres: {}: {}", db.code().code(), db.message()))
        }
        None => StoreError::Backend(format!("postgres: {}", chain(&e))),
    }
}

/// An error with its causes (a TLS failure says why only in its source).
fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cause = c.source();
    }
    s
}

pub(super) fn is_unique_violation(e: &tokio_postgres::Error) -> bool {
    e.code() == Some(&SqlState::UNIQUE_VIOLATION)
}

/// A connection from the pool.
pub(super) async fn conn(pool: &Pool) -> StoreResult<Object> {
    pool.get()
        .await
        .map_err(|e| StoreError::Backend(format!("no PostgreSQL connection: {}", chain(&e))))
}

/// Millisecond precision, as the API and SQLite write times.
pub(super) fn ms(t: DateTime<Utc>) -> DateTime<Utc> {
    t.trunc_subsecs(3)
}

impl Columns for Row {
    fn text(&self, i: usize) -> StoreResult<String> {
        self.try_get(i).map_err(pg)
    }
    fn opt_text(&self, i: usize) -> StoreResult<Option<String>> {
        self.try_get(i).map_err(pg)
    }
    /// Counts are BIGINT or INTEGER, flags BOOLEAN: all read as i64.
    fn int(&self, i: usize) -> StoreResult<i64> {
        let t = self.columns().get(i).map(|c| c.type_().clone());
        match t {
            Some(Type::INT4) => self.try_get::<_, i32>(i).map(i64::from).map_err(pg),
            Some(Type::INT2) => self.try_get::<_, i16>(i).map(i64::from).map_err(pg),
            Some(Type::BOOL) => self.try_get::<_, bool>(i).map(i64::from).map_err(pg),
            _ => self.try_get(i).map_err(pg),
        }
    }
    fn float(&self, i: usize) -> StoreResult<f64> {
        self.try_get(i).map_err(pg)
    }
    fn opt_float(&self, i: usize) -> StoreResult<Option<f64>> {
        self.try_get(i).map_err(pg)
    }
    fn time(&self, i: usize) -> StoreResult<String> {
        Ok(ts(self.try_get::<_, DateTime<Utc>>(i).map_err(pg)?))
    }
    fn opt_time(&self, i: usize) -> StoreResult<Option<String>> {
        Ok(self
            .try_get::<_, Option<DateTime<Utc>>>(i)
            .map_err(pg)?
            .map(ts))
    }
}

impl PostgresStore {
    /// Connects to `url` (`postgres://user@host:port/db?sslmode=...&sslrootcert=...`) with
    /// at most `pool_size` connections and migrates the database.
    pub fn connect(url: &str, pool_size: u32) -> StoreResult<PostgresStore> {
        let (url, tls) = tls::split_url(url)?;
        let mut config: tokio_postgres::Config = url
            .parse()
            .map_err(|e| StoreError::Config(format!("the database URL does not parse: {e}")))?;
        config.ssl_mode(tls.ssl_mode());
        if config.get_connect_timeout().is_none() {
            config.connect_timeout(Duration::from_secs(10));
        }
        let connector = tls.connector()?;
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("postgres")
            .enable_all()
            .build()?;
        let manager = Manager::from_config(
            config.clone(),
            connector.clone(),
            ManagerConfig {
                recycling_method: RecyclingMethod::Fast,
            },
        );
        let pool = Pool::builder(manager)
            .max_size(pool_size.max(2) as usize)
            .runtime(deadpool_postgres::Runtime::Tokio1)
            .wait_timeout(Some(Duration::from_secs(10)))
            .create_timeout(Some(Duration::from_secs(10)))
            .build()
            .map_err(|e| StoreError::Backend(format!("the PostgreSQL pool: {e}")))?;
        let store = PostgresStore {
            listener: Arc::new(listen::Listener::new(
                config,
                connector,
                rt.handle().clone(),
            )),
            rt: Some(rt),
            pool,
        };
        store.run(|pool| async move { migrate(&mut *conn(&pool).await?).await })?;
        Ok(store)
    }

    /// Runs `f` (given the pool) on the store's runtime and waits for its answer.
    fn run<T, F, Fut>(&self, f: F) -> StoreResult<T>
    where
        T: Send + 'static,
        F: FnOnce(Pool) -> Fut,
        Fut: Future<Output = StoreResult<T>> + Send + 'static,
    {
        let rt = self
            .rt
            .as_ref()
            .ok_or_else(|| StoreError::Backend("the store is closed".into()))?;
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let fut = f(self.pool.clone());
        rt.spawn(async move {
            let _ = tx.send(fut.await);
        });
        rx.recv()
            .map_err(|_| StoreError::Backend("the store's runtime stopped".into()))?
    }
}

impl Drop for PostgresStore {
    fn drop(&mut self) {
        self.pool.close();
        if let Some(rt) = self.rt.take() {
            rt.shutdown_background();
        }
    }
}

/// Applies the migrations not yet recorded, in one transaction under the advisory lock; a
/// database of a release before the shared numbering has its count mapped first.
async fn migrate(c: &mut tokio_postgres::Client) -> StoreResult<()> {
    let tx = c.transaction().await.map_err(pg)?;
    tx.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK])
        .await
        .map_err(pg)?;
    tx.batch_execute(
        "CREATE TABLE IF NOT EXISTS ablation_schema (
             version INTEGER PRIMARY KEY,
             applied_at TIMESTAMPTZ NOT NULL DEFAULT now()
         );
         ALTER TABLE ablation_schema ADD COLUMN IF NOT EXISTS name TEXT",
    )
    .await
    .map_err(pg)?;
    let row = tx
        .query_one(
            "SELECT COALESCE(MAX(version), 0), COALESCE(MAX(version) FILTER (WHERE name IS NULL), 0) \
             FROM ablation_schema",
            &[],
        )
        .await
        .map_err(pg)?;
    let (max, unnamed): (i32, i32) = (row.get(0), row.get(1));
    let mut version = u32::try_from(max).map_err(|_| migrations::newer(0))?;
    if unnamed > 0 {
        // Rows without names: the count of a release before the shared numbering.
        version = migrations::legacy_version(Legacy::Postgres, unnamed as u32)?;
        tx.execute("DELETE FROM ablation_schema", &[])
            .await
            .map_err(pg)?;
        for m in &migrations::MIGRATIONS[..version as usize] {
            record(&tx, m).await?;
        }
    }
    for m in migrations::pending(version)? {
        tx.batch_execute(m.postgres)
            .await
            .map_err(|e| StoreError::Backend(format!("migration {}: {}", m.name, pg(e))))?;
        record(&tx, m).await?;
    }
    tx.commit().await.map_err(pg)?;
    if version < migrations::LATEST {
        tracing::info!(
            from = version,
            to = migrations::LATEST,
            "store schema migrated"
        );
    }
    Ok(())
}

async fn record(
    tx: &tokio_postgres::Transaction<'_>,
    m: &migrations::Migration,
) -> StoreResult<()> {
    tx.execute(
        "INSERT INTO ablation_schema (version, name) VALUES ($1, $2)",
        &[&(m.version as i32), &m.name],
    )
    .await
    .map_err(pg)?;
    Ok(())
}

impl Store for PostgresStore {
    fn ping(&self) -> StoreResult<()> {
        self.run(|pool| async move {
            conn(&pool)
                .await?
                .simple_query("SELECT 1")
                .await
                .map_err(pg)?;
            Ok(())
        })
    }

    fn backend(&self) -> Backend {
        Backend::Postgres
    }
}
