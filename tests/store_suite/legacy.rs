//! Databases the releases before the shared migration numbering wrote: made here with those
//! releases' own migration SQL (kept as fixtures in `tests/data/store/legacy/`), their
//! rows written as those releases wrote them, then opened by this code. Nothing is lost,
//! and the schema reached is the one a fresh database gets.

use super::*;
use ablation_planner::service::store::{PostgresStore, SqliteStore};

const SQLITE_OLD: [&str; 5] = [
    include_str!("../data/store/legacy/sqlite/0001_initial.sql"),
    include_str!("../data/store/legacy/sqlite/0002_leases_and_beliefs.sql"),
    include_str!("../data/store/legacy/sqlite/0003_access_keys_audit.sql"),
    include_str!("../data/store/legacy/sqlite/0004_adaptive_step_estimate.sql"),
    include_str!("../data/store/legacy/sqlite/0005_fb3d_observe_batches.sql"),
];

const POSTGRES_OLD: [&str; 4] = [
    include_str!("../data/store/legacy/postgres/0001_initial.sql"),
    include_str!("../data/store/legacy/postgres/0002_access_keys_audit.sql"),
    include_str!("../data/store/legacy/postgres/0003_adaptive_step_estimate.sql"),
    include_str!("../data/store/legacy/postgres/0004_fb3d_observe_batches.sql"),
];

const BELIEF: &str = r#"{"surface":[[0.0,0.0,-0.125]]}"#;

/// The DDL of every table and index but the migration record, by name.
fn sqlite_schema(c: &rusqlite::Connection) -> Vec<(String, String)> {
    c.prepare(
        "SELECT name, sql FROM sqlite_master WHERE sql IS NOT NULL \
         AND name NOT IN ('ablation_schema', 'sqlite_sequence') ORDER BY name",
    )
    .unwrap()
    .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
    .unwrap()
    .collect::<Result<_, _>>()
    .unwrap()
}

#[test]
fn a_sqlite_database_at_the_old_fifth_migration_moves_forward_without_loss() {
    let (old, fresh) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (job, session) = (Uuid::new_v4(), Uuid::new_v4());
    let owner = Uuid::new_v4();
    let cut_json = serde_json::to_string(&cut(0.1)).unwrap();
    let cuts_json = serde_json::to_string(&vec![cut(0.1)]).unwrap();
    {
        let mut c = rusqlite::Connection::open(old.path().join("ablation.db")).unwrap();
        let tx = c.transaction().unwrap();
        for sql in SQLITE_OLD {
            tx.execute_batch(sql).unwrap();
        }
        tx.pragma_update(None, "user_version", 5).unwrap();
        tx.execute(
            "INSERT INTO jobs (id, state, body, created_at, started_at, attempts, owner, \
             lease_until, submitted_by) VALUES (?1, 'running', '{\"seed\":1}', \
             '2025-05-01T10:00:00.000Z', '2025-05-01T10:00:01.000Z', 2, ?2, \
             '2025-05-01T10:00:31.000Z', 'alice')",
            rusqlite::params![job.to_string(), owner.to_string()],
        )
        .unwrap();
        tx.execute(
            "INSERT INTO sessions (id, body, created_at, updated_at, cuts_done, initial_cost, \
             initial_metrics, next_cut, predicted_cost, work, rounds, belief, submitted_by, \
             next_cuts) VALUES (?1, '{\"scenario\":\"two-cut\"}', '2025-05-01T10:00:00.000Z', \
             '2025-05-01T10:01:00.000Z', 1, 2.5, '{\"cost\":2.5}', ?2, 0.5, 77, 1, ?3, 'bob', ?4)",
            rusqlite::params![session.to_string(), cut_json, BELIEF, cuts_json],
        )
        .unwrap();
        tx.execute(
            "INSERT INTO session_steps (session_id, step, at, cut, observed, metrics, next_cut, \
             predicted_cost, work, estimate, cuts, next_cuts) VALUES (?1, 1, \
             '2025-05-01T10:01:00.000Z', ?2, '[[0.0,0.0,-0.125]]', '{\"cost\":1.0}', ?2, 0.5, \
             77, NULL, ?3, ?3)",
            rusqlite::params![session.to_string(), cut_json, cuts_json],
        )
        .unwrap();
        tx.execute(
            "INSERT INTO audit (at, actor, client_ip, action, target, status) VALUES \
             ('2025-05-01T10:00:00.000Z', 'alice', '10.0.0.1', 'submit_job', ?1, 202)",
            [job.to_string()],
        )
        .unwrap();
        tx.commit().unwrap();
    }

    let s = SqliteStore::open(old.path()).unwrap();
    let j = s.job(job).unwrap().unwrap();
    assert_eq!(
        (j.state, j.attempts, j.owner, j.submitted_by.as_deref()),
        (JobState::Running, 2, Some(owner), Some("alice"))
    );
    assert_eq!(
        j.lease_until.map(|t| t.to_rfc3339()).as_deref(),
        Some("2025-05-01T10:00:31+00:00")
    );
    let st = s.session(session).unwrap().unwrap();
    assert_eq!((st.cuts_done, st.rounds, st.work), (1, 1, 77));
    assert_eq!(st.submitted_by.as_deref(), Some("bob"));
    assert_eq!(st.belief.unwrap().surface, vec![[0.0, 0.0, -0.125]]);
    assert_eq!(st.next_cuts.len(), 1);
    let steps = s.session_steps(session).unwrap();
    assert_eq!((steps.len(), steps[0].cuts.len()), (1, 1));
    let audit = s.audit_log(10, None).unwrap();
    assert_eq!(audit.len(), 1);
    assert_eq!(audit[0].entry.actor.as_deref(), Some("alice"));
    drop(s);
    drop(SqliteStore::open(fresh.path()).unwrap());

    let (a, b) = (
        rusqlite::Connection::open(old.path().join("ablation.db")).unwrap(),
        rusqlite::Connection::open(fresh.path().join("ablation.db")).unwrap(),
    );
    assert_eq!(
        sqlite_schema(&a),
        sqlite_schema(&b),
        "the same schema either way"
    );
    assert_eq!(recorded(&a), names());
    assert_eq!(recorded(&b), names());
}

/// Columns of the store's tables on PostgreSQL: (table, position, column, type, nullable).
fn pg_columns(c: &mut ::postgres::Client) -> Vec<(String, i32, String, String, String)> {
    c.query(
        "SELECT table_name::text, ordinal_position::int, column_name::text, data_type::text, \
         is_nullable::text FROM information_schema.columns WHERE table_schema = 'public' \
         AND table_name IN ('jobs', 'sessions', 'session_steps', 'audit') \
         ORDER BY table_name, ordinal_position",
        &[],
    )
    .unwrap()
    .iter()
    .map(|r| (r.get(0), r.get(1), r.get(2), r.get(3), r.get(4)))
    .collect()
}

fn pg_indexes(c: &mut ::postgres::Client) -> Vec<(String, String)> {
    c.query(
        "SELECT indexname::text, indexdef FROM pg_indexes WHERE schemaname = 'public' \
         AND tablename <> 'ablation_schema' ORDER BY indexname",
        &[],
    )
    .unwrap()
    .iter()
    .map(|r| (r.get(0), r.get(1)))
    .collect()
}

/// A PostgreSQL database at each old count (1: the first shared-store release; 4: the
/// last before the shared numbering) moves forward without loss, to the fresh schema.
#[test]
fn a_postgres_database_of_the_old_numbering_moves_forward_without_loss() {
    let test = "a_postgres_database_of_the_old_numbering_moves_forward_without_loss";
    if !super::pg::available(test) {
        return;
    }
    let fresh = super::pg::test_db(test).unwrap();
    drop(PostgresStore::connect(&fresh.url, 2).unwrap());
    let (want_cols, want_idx) = {
        let mut c = fresh.client();
        (pg_columns(&mut c), pg_indexes(&mut c))
    };
    for old in [1usize, 4] {
        let db = super::pg::test_db(test).unwrap();
        let job = Uuid::new_v4();
        {
            let mut c = db.client();
            let mut tx = c.transaction().unwrap();
            tx.batch_execute(
                "CREATE TABLE ablation_schema (version INTEGER PRIMARY KEY, \
                 applied_at TIMESTAMPTZ NOT NULL DEFAULT now())",
            )
            .unwrap();
            for (i, sql) in POSTGRES_OLD[..old].iter().enumerate() {
                tx.batch_execute(sql).unwrap();
                tx.execute(
                    "INSERT INTO ablation_schema (version) VALUES ($1)",
                    &[&(i as i32 + 1)],
                )
                .unwrap();
            }
            tx.execute(
                "INSERT INTO jobs (id, state, body, created_at, finished_at, result, attempts) \
                 VALUES ($1, 'succeeded', '{\"seed\":2}', '2025-05-01T10:00:00Z', \
                 '2025-05-01T10:00:05Z', '{\"cuts\":[]}', 1)",
                &[&job.to_string()],
            )
            .unwrap();
            tx.commit().unwrap();
        }
        let s = PostgresStore::connect(&db.url, 2).unwrap();
        let j = s.job(job).unwrap().unwrap();
        assert_eq!((j.state, j.attempts), (JobState::Succeeded, 1), "old {old}");
        assert_eq!(
            s.job_result(job).unwrap().as_deref(),
            Some(r#"{"cuts":[]}"#)
        );
        assert_eq!(j.body, json!({"seed": 2}));
        drop(s);
        let mut c = db.client();
        assert_eq!(
            pg_columns(&mut c),
            want_cols,
            "old {old}: the fresh columns"
        );
        assert_eq!(pg_indexes(&mut c), want_idx, "old {old}: the fresh indexes");
        let rows: Vec<(i64, String)> = c
            .query(
                "SELECT version::bigint, name FROM ablation_schema ORDER BY version",
                &[],
            )
            .unwrap()
            .iter()
            .map(|r| (r.get(0), r.get(1)))
            .collect();
        assert_eq!(rows, names(), "old {old}");
    }
}
