//! The schema's history: one list of numbered migrations, one concept each, with the same
//! number and name on every backend and a body in each backend's own SQL
//! (`migrations/sqlite/NNNN_name.sql`, `migrations/postgres/NNNN_name.sql`). A schema
//! change appends one entry here and one file per backend.
//!
//! Both backends record what they applied in a table `ablation_schema (version, name,
//! applied_at)`. Releases before this numbering counted differently (SQLite's
//! `PRAGMA user_version` 1-5, PostgreSQL's `ablation_schema` 1-4 without names, where
//! PostgreSQL's first migration held SQLite's first two); [`legacy_version`] maps those
//! counts onto this list, so that such a database migrates forward in place.

use super::{StoreError, StoreResult};

/// One schema change.
#[derive(Debug, Clone, Copy)]
pub struct Migration {
    /// 1-based, dense: the n-th migration has version n.
    pub version: u32,
    /// `NNNN_name`, as the files are named.
    pub name: &'static str,
    pub sqlite: &'static str,
    pub postgres: &'static str,
}

macro_rules! migrations {
    ($($version:literal $name:literal),* $(,)?) => {
        [$(Migration {
            version: $version,
            name: $name,
            sqlite: include_str!(concat!("migrations/sqlite/", $name, ".sql")),
            postgres: include_str!(concat!("migrations/postgres/", $name, ".sql")),
        }),*]
    };
}

/// Every migration, in order.
pub const MIGRATIONS: [Migration; 8] = migrations![
    1 "0001_jobs_and_sessions",
    2 "0002_job_leases",
    3 "0003_session_beliefs",
    4 "0004_access_audit",
    5 "0005_step_estimate",
    6 "0006_observe_batches",
    7 "0007_plan_repair",
    8 "0008_outbox",
];

/// The schema version this code writes.
pub(super) const LATEST: u32 = MIGRATIONS.len() as u32;

/// The counts of releases before this numbering, per backend: index = the old count,
/// value = the version here it stands for.
const SQLITE_LEGACY: [u32; 6] = [0, 1, 3, 4, 5, 6];
const POSTGRES_LEGACY: [u32; 5] = [0, 3, 4, 5, 6];

/// The backends' old schema counters.
#[derive(Debug, Clone, Copy)]
pub(super) enum Legacy {
    /// `PRAGMA user_version` of a database without `ablation_schema`.
    Sqlite,
    /// `MAX(version)` of an `ablation_schema` whose rows have no name.
    Postgres,
}

/// The version here that an old count stands for; a count no release wrote is a newer
/// release's, and refused.
pub(super) fn legacy_version(kind: Legacy, old: u32) -> StoreResult<u32> {
    let map: &[u32] = match kind {
        Legacy::Sqlite => &SQLITE_LEGACY,
        Legacy::Postgres => &POSTGRES_LEGACY,
    };
    map.get(old as usize).copied().ok_or_else(|| newer(old))
}

/// The error for a database some newer release migrated.
pub(super) fn newer(version: u32) -> StoreError {
    StoreError::Conflict(format!(
        "the database has schema version {version}, written by a newer release; this one \
         knows versions up to {LATEST}"
    ))
}

/// The migrations a database at `version` still needs, or the refusal of a newer one.
pub(super) fn pending(version: u32) -> StoreResult<&'static [Migration]> {
    if version > LATEST {
        return Err(newer(version));
    }
    Ok(&MIGRATIONS[version as usize..])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_are_dense_and_named_by_their_number() {
        for (i, m) in MIGRATIONS.iter().enumerate() {
            assert_eq!(m.version as usize, i + 1);
            assert_eq!(m.name[..4].parse::<u32>().unwrap(), m.version, "{}", m.name);
            for body in [m.sqlite, m.postgres] {
                let first = body.lines().next().unwrap_or_default();
                assert!(
                    first.starts_with(&format!("-- Migration {}:", m.version)),
                    "{}: {first}",
                    m.name
                );
            }
        }
    }

    #[test]
    fn old_counts_map_onto_the_list() {
        // The last releases before this numbering stood at what is now migration 6.
        assert_eq!(legacy_version(Legacy::Sqlite, 5).unwrap(), 6);
        assert_eq!(legacy_version(Legacy::Postgres, 4).unwrap(), 6);
        assert_eq!(legacy_version(Legacy::Postgres, 1).unwrap(), 3);
        assert!(matches!(
            legacy_version(Legacy::Sqlite, 99),
            Err(StoreError::Conflict(_))
        ));
    }
}
