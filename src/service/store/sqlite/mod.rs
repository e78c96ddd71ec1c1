//! The embedded store: SQLite in `DATA_DIR/ablation.db` (rusqlite, WAL mode).
//!
//! The schema is brought up to date at start-up by the shared numbered migrations
//! ([`super::migrations`]), all in one transaction; `ablation_schema` records them, and
//! `PRAGMA user_version` mirrors the latest, so that a release before the shared numbering
//! (which counted with `user_version` alone) refuses a database this one wrote. Migration 1
//! is the first release's schema unchanged, so a database it wrote upgrades in place.
//!
//! The file uses incremental auto-vacuum: retention frees pages, and [`Store::reclaim_space`]
//! gives them back a few at a time, taking the writer for one short step at a time, never a
//! full `VACUUM` that would stall every write. A database made before that setting is
//! converted once, at open, before anything else uses it.
//!
//! The queue's statements are in `jobs.rs`, the sessions' and the audit log's in
//! `sessions.rs`, the outbox's in `outbox.rs`.

mod jobs;
mod outbox;
mod sessions;

use std::fs::File;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Duration;

use rusqlite::{Connection, OpenFlags, OptionalExtension, Row, TransactionBehavior};

use super::migrations::{self, Legacy};
use super::rows::Columns;
use super::{Backend, Store, StoreError, StoreResult};
use crate::service::lock;

const READERS: usize = 4;
/// Pages one reclaim step gives back (4 KiB each): a step holds the writer for about a
/// millisecond.
const RECLAIM_STEP_PAGES: u32 = 256;
/// At most this many steps per sweep; what is left waits for the next sweep.
const RECLAIM_MAX_STEPS: usize = 4096;

/// One writer connection and a few read-only ones (WAL lets them read while the writer
/// commits), each behind a std Mutex. The data directory is locked (`ablation.lock`) so
/// that two processes never share it.
pub struct SqliteStore {
    writer: Mutex<Connection>,
    readers: Vec<Mutex<Connection>>,
    next_reader: AtomicUsize,
    _lock: File,
}

impl From<rusqlite::Error> for StoreError {
    fn from(e: rusqlite::Error) -> Self {
        StoreError::Backend(e.to_string())
    }
}

impl Columns for Row<'_> {
    fn text(&self, i: usize) -> StoreResult<String> {
        Ok(self.get(i)?)
    }
    fn opt_text(&self, i: usize) -> StoreResult<Option<String>> {
        Ok(self.get(i)?)
    }
    fn int(&self, i: usize) -> StoreResult<i64> {
        Ok(self.get(i)?)
    }
    fn float(&self, i: usize) -> StoreResult<f64> {
        Ok(self.get(i)?)
    }
    fn opt_float(&self, i: usize) -> StoreResult<Option<f64>> {
        Ok(self.get(i)?)
    }
    fn time(&self, i: usize) -> StoreResult<String> {
        Ok(self.get(i)?)
    }
    fn opt_time(&self, i: usize) -> StoreResult<Option<String>> {
        Ok(self.get(i)?)
    }
}

impl SqliteStore {
    /// Opens (creating when missing) the store in `dir` and migrates it.
    pub fn open(dir: &Path) -> StoreResult<SqliteStore> {
        std::fs::create_dir_all(dir)?;
        let lock_file = File::create(dir.join("ablation.lock"))?;
        lock_file.try_lock().map_err(|_| {
            StoreError::Conflict(format!(
                "data directory {} is in use by another ablation-planner process",
                dir.display()
            ))
        })?;
        let path = dir.join("ablation.db");
        let mut writer = Connection::open(&path)?;
        writer.busy_timeout(Duration::from_secs(5))?;
        incremental_vacuum(&writer)?;
        // WAL: readers never block the writer. synchronous=NORMAL in WAL mode loses nothing
        // when the process dies (kill -9); only an OS crash may lose the last commits.
        writer.pragma_update(None, "journal_mode", "WAL")?;
        writer.pragma_update(None, "synchronous", "NORMAL")?;
        migrate(&mut writer)?;
        let mut readers = Vec::with_capacity(READERS);
        for _ in 0..READERS {
            let c = Connection::open_with_flags(
                &path,
                OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
            )?;
            c.busy_timeout(Duration::from_secs(5))?;
            readers.push(Mutex::new(c));
        }
        Ok(SqliteStore {
            writer: Mutex::new(writer),
            readers,
            next_reader: AtomicUsize::new(0),
            _lock: lock_file,
        })
    }

    fn read<T>(&self, f: impl FnOnce(&Connection) -> StoreResult<T>) -> StoreResult<T> {
        let n = self.readers.len();
        let start = self.next_reader.fetch_add(1, Ordering::Relaxed) % n;
        for i in 0..n {
            if let Ok(c) = self.readers[(start + i) % n].try_lock() {
                return f(&c);
            }
        }
        f(&lock(&self.readers[start]))
    }

    fn write<T>(&self, f: impl FnOnce(&mut Connection) -> StoreResult<T>) -> StoreResult<T> {
        f(&mut lock(&self.writer))
    }
}

/// Every row a statement returns, read by `f`.
fn all<T>(
    st: &mut rusqlite::CachedStatement<'_>,
    params: impl rusqlite::Params,
    f: impl Fn(&Row<'_>) -> StoreResult<T>,
) -> StoreResult<Vec<T>> {
    let mut rows = st.query(params)?;
    let mut out = Vec::new();
    while let Some(r) = rows.next()? {
        out.push(f(r)?);
    }
    Ok(out)
}

/// The first row a statement returns, if any, read by `f`.
fn first<T>(
    st: &mut rusqlite::CachedStatement<'_>,
    params: impl rusqlite::Params,
    f: impl Fn(&Row<'_>) -> StoreResult<T>,
) -> StoreResult<Option<T>> {
    let mut rows = st.query(params)?;
    rows.next()?.map(f).transpose()
}

/// Puts the file in incremental auto-vacuum mode: set before the first table on a new
/// file; an older file is rebuilt once (the only full `VACUUM`, before anyone writes).
fn incremental_vacuum(c: &Connection) -> StoreResult<()> {
    const INCREMENTAL: i64 = 2;
    let mode: i64 = c.query_row("PRAGMA auto_vacuum", [], |r| r.get(0))?;
    if mode == INCREMENTAL {
        return Ok(());
    }
    let tables: i64 = c.query_row(
        "SELECT COUNT(*) FROM sqlite_master WHERE type = 'table'",
        [],
        |r| r.get(0),
    )?;
    c.pragma_update(None, "auto_vacuum", "INCREMENTAL")?;
    if tables > 0 {
        tracing::info!("converting the store to incremental auto-vacuum (once)");
        c.execute_batch("VACUUM")?;
    }
    Ok(())
}

/// Applies the migrations not yet recorded, in one transaction; a database of a release
/// before the shared numbering has its count mapped first.
fn migrate(c: &mut Connection) -> StoreResult<()> {
    let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
    let recorded: bool = tx.query_row(
        "SELECT COUNT(*) > 0 FROM sqlite_master WHERE type = 'table' AND name = 'ablation_schema'",
        [],
        |r| r.get(0),
    )?;
    let counted: u32 = tx.pragma_query_value(None, "user_version", |r| r.get(0))?;
    let version = if recorded {
        if counted > migrations::LATEST {
            return Err(migrations::newer(counted));
        }
        let v: i64 = tx.query_row(
            "SELECT COALESCE(MAX(version), 0) FROM ablation_schema",
            [],
            |r| r.get(0),
        )?;
        u32::try_from(v).map_err(|_| migrations::newer(u32::MAX))?
    } else {
        let v = migrations::legacy_version(Legacy::Sqlite, counted)?;
        tx.execute_batch(
            "CREATE TABLE ablation_schema (
                 version INTEGER PRIMARY KEY,
                 name TEXT NOT NULL,
                 applied_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
             )",
        )?;
        for m in &migrations::MIGRATIONS[..v as usize] {
            tx.execute(
                "INSERT INTO ablation_schema (version, name) VALUES (?1, ?2)",
                rusqlite::params![m.version, m.name],
            )?;
        }
        v
    };
    for m in migrations::pending(version)? {
        tx.execute_batch(m.sqlite)
            .map_err(|e| StoreError::Backend(format!("migration {}: {e}", m.name)))?;
        tx.execute(
            "INSERT INTO ablation_schema (version, name) VALUES (?1, ?2)",
            rusqlite::params![m.version, m.name],
        )?;
    }
    tx.pragma_update(None, "user_version", migrations::LATEST)?;
    tx.commit()?;
    if version < migrations::LATEST {
        tracing::info!(
            from = version,
            to = migrations::LATEST,
            "store schema migrated"
        );
    }
    Ok(())
}

impl Store for SqliteStore {
    fn ping(&self) -> StoreResult<()> {
        self.read(|c| {
            c.query_row("SELECT 1", [], |r| r.get::<_, i64>(0))?;
            Ok(())
        })
    }

    fn backend(&self) -> Backend {
        Backend::Sqlite
    }

    /// Gives the free pages back [`RECLAIM_STEP_PAGES`] at a time, taking the writer for
    /// each step alone, then checkpoints the WAL without waiting for readers.
    fn reclaim_space(&self) -> StoreResult<()> {
        let mut freed = 0i64;
        for _ in 0..RECLAIM_MAX_STEPS {
            let left = self.write(|c| {
                let before: i64 = c.query_row("PRAGMA freelist_count", [], |r| r.get(0))?;
                if before == 0 {
                    return Ok(0);
                }
                c.execute_batch(&format!("PRAGMA incremental_vacuum({RECLAIM_STEP_PAGES})"))?;
                let after: i64 = c.query_row("PRAGMA freelist_count", [], |r| r.get(0))?;
                freed += before - after;
                Ok(after)
            })?;
            if left == 0 {
                break;
            }
        }
        if freed > 0 {
            self.write(|c| {
                c.query_row("PRAGMA wal_checkpoint(PASSIVE)", [], |_| Ok(()))
                    .optional()?;
                Ok(())
            })?;
            tracing::info!(pages = freed, "store space given back");
        }
        Ok(())
    }
}
