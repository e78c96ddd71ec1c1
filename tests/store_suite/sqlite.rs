//! The suite on SQLite, and SQLite's own checks.

use super::*;
use ablation_planner::service::store::SqliteStore;

fn make() -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let store = SqliteStore::open(dir.path()).unwrap();
    Fixture {
        store: Arc::new(store),
        _keep: Box::new(dir),
    }
}

fn makers(_test: &str) -> Option<fn() -> Fixture> {
    Some(make)
}

all_checks!(makers);

#[test]
fn everything_is_there_after_a_reopen_and_one_process_holds_the_directory() {
    let dir = tempfile::tempdir().unwrap();
    let s = SqliteStore::open(dir.path()).unwrap();
    let id = submit(&s, json!({"a": [1.5, 2]}));
    let err = SqliteStore::open(dir.path())
        .err()
        .expect("the directory is locked");
    assert!(matches!(err, StoreError::Conflict(_)), "{err}");
    assert!(err.to_string().contains("in use"), "{err}");
    let before = s.job(id).unwrap();
    drop(s);
    let s = SqliteStore::open(dir.path()).unwrap();
    assert_eq!(s.job(id).unwrap(), before);
}

#[test]
fn a_corrupt_row_is_an_error_naming_it_not_a_default() {
    let dir = tempfile::tempdir().unwrap();
    let s = SqliteStore::open(dir.path()).unwrap();
    let id = submit(&s, json!({}));
    let c = rusqlite::Connection::open(dir.path().join("ablation.db")).unwrap();
    c.execute(
        "UPDATE jobs SET progress = 'not json' WHERE id = ?1",
        [id.to_string()],
    )
    .unwrap();
    match s.job(id) {
        Err(StoreError::Corrupt { what, detail }) => {
            assert!(what.contains(&id.to_string()), "{what}");
            assert!(detail.contains("progress"), "{detail}");
        }
        other => panic!("not corrupt: {other:?}"),
    }
    // A queued row that does not decode fails at its claim instead of blocking the queue.
    let next = submit(&s, json!({}));
    c.execute(
        "UPDATE jobs SET body = '{' WHERE id = ?1",
        [next.to_string()],
    )
    .unwrap();
    c.execute("DELETE FROM jobs WHERE id = ?1", [id.to_string()])
        .unwrap();
    let l = lease(Uuid::new_v4(), t0());
    assert!(matches!(
        s.claim_next_job(l, t0()),
        Err(StoreError::Corrupt { .. })
    ));
    let state: String = c
        .query_row(
            "SELECT state FROM jobs WHERE id = ?1",
            [next.to_string()],
            |r| r.get(0),
        )
        .unwrap();
    assert_eq!(state, "failed");
    assert!(s.claim_next_job(l, t0()).unwrap().is_none());
}

/// The schema of the first release, as it created it.
const RELEASED_SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    state TEXT NOT NULL,
    body TEXT NOT NULL,
    idempotency_key TEXT UNIQUE,
    created_at TEXT NOT NULL,
    started_at TEXT,
    finished_at TEXT,
    progress TEXT,
    result TEXT,
    error TEXT,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    attempts INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs (state, seq);
CREATE TABLE IF NOT EXISTS sessions (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    body TEXT NOT NULL,
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL,
    cuts_done INTEGER NOT NULL,
    initial_cost REAL NOT NULL,
    initial_metrics TEXT NOT NULL,
    truth TEXT,
    next_cut TEXT,
    reason TEXT,
    predicted_cost REAL,
    work INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS session_steps (
    session_id TEXT NOT NULL,
    step INTEGER NOT NULL,
    at TEXT NOT NULL,
    cut TEXT NOT NULL,
    observed TEXT NOT NULL,
    metrics TEXT NOT NULL,
    next_cut TEXT,
    reason TEXT,
    predicted_cost REAL NOT NULL,
    work INTEGER NOT NULL,
    PRIMARY KEY (session_id, step)
);
";

#[test]
fn migration_1_is_the_released_schema() {
    let m1 = include_str!("../../src/service/store/migrations/sqlite/0001_jobs_and_sessions.sql");
    let sql: String = m1
        .lines()
        .filter(|l| !l.starts_with("--"))
        .map(|l| format!("{l}\n"))
        .collect();
    assert_eq!(sql.trim(), RELEASED_SCHEMA.trim());
}

/// A database the first release wrote (its schema, its rows, as it encoded them) opens
/// with everything there, upgraded in place; its running job is taken back at once.
#[test]
fn a_database_of_the_first_release_upgrades_in_place() {
    let dir = tempfile::tempdir().unwrap();
    let (queued, running, done) = (Uuid::new_v4(), Uuid::new_v4(), Uuid::new_v4());
    let (stepped, fresh) = (Uuid::new_v4(), Uuid::new_v4());
    let observed = vec![[0.0, 0.0, -0.123456789012345_f64], [0.25, 0.0, 1e-17]];
    let progress =
        r#"{"round":3,"nodes_expanded":900,"best_cost":0.1234567890123,"cuts":4,"elapsed_s":1.5}"#;
    let cut_json = serde_json::to_string(&cut(0.3)).unwrap();
    let initial_cost = 12.345678901234567_f64;
    {
        let c = rusqlite::Connection::open(dir.path().join("ablation.db")).unwrap();
        c.execute_batch(RELEASED_SCHEMA).unwrap();
        let job = |id: Uuid, state: &str, body: &str, result: Option<&str>, attempts: i64| {
            c.execute(
                    "INSERT INTO jobs (id, state, body, idempotency_key, created_at, started_at, \
                     progress, result, attempts) VALUES (?1, ?2, ?3, ?4, '2025-03-01T10:00:00.000Z', \
                     '2025-03-01T10:00:01.000Z', ?5, ?6, ?7)",
                    rusqlite::params![
                        id.to_string(),
                        state,
                        body,
                        (state == "queued").then_some("key-1"),
                        (state != "queued").then_some(progress),
                        result,
                        attempts
                    ],
                )
                .unwrap();
        };
        job(
            queued,
            "queued",
            r#"{"scenario":"two-cut","seed":4}"#,
            None,
            0,
        );
        job(running, "running", r#"{"scenario":"square-well"}"#, None, 1);
        job(
            done,
            "succeeded",
            r#"{"scenario":"sawtooth"}"#,
            Some(r#"{"cuts":[]}"#),
            1,
        );
        for (id, cuts_done, next) in [(stepped, 2, None), (fresh, 0, Some(&cut_json))] {
            c.execute(
                    "INSERT INTO sessions (id, body, created_at, updated_at, cuts_done, \
                     initial_cost, initial_metrics, truth, next_cut, reason, predicted_cost, work) \
                     VALUES (?1, '{\"scenario\":\"two-cut\"}', '2025-03-01T10:00:00.000Z', \
                     '2025-03-01T10:05:00.000Z', ?2, ?3, '{\"cost\":12.3}', NULL, ?4, ?5, 0.5, 4200)",
                    rusqlite::params![
                        id.to_string(),
                        cuts_done,
                        initial_cost,
                        next,
                        next.is_none().then_some("\"max_cuts\"")
                    ],
                )
                .unwrap();
        }
        for k in 1..=2i64 {
            let z = -(k as f64) * 0.1;
            let obs = if k == 2 {
                observed.clone()
            } else {
                vec![[0.0, 0.0, z]]
            };
            c.execute(
                "INSERT INTO session_steps (session_id, step, at, cut, observed, metrics, \
                     next_cut, reason, predicted_cost, work) VALUES (?1, ?2, \
                     '2025-03-01T10:01:00.000Z', ?3, ?4, '{\"cost\":1.0}', ?5, ?6, 0.5, 2100)",
                rusqlite::params![
                    stepped.to_string(),
                    k,
                    cut_json,
                    serde_json::to_string(&obs).unwrap(),
                    (k == 1).then_some(&cut_json),
                    (k == 2).then_some("\"max_cuts\"")
                ],
            )
            .unwrap();
        }
    }

    let s = SqliteStore::open(dir.path()).unwrap();
    let q = s.job(queued).unwrap().unwrap();
    assert_eq!(q.state, JobState::Queued);
    assert_eq!(q.body, json!({"scenario": "two-cut", "seed": 4}));
    assert_eq!(q.created_at.to_rfc3339(), "2025-03-01T10:00:00+00:00");
    assert_eq!((q.owner, q.lease_until), (None, None));
    // The idempotency key still replays (compared as the text the release stored).
    match s
        .submit_job(
            new_job(json!({"seed": 4, "scenario": "two-cut"}), Some("key-1")),
            10,
        )
        .unwrap()
    {
        Submitted::Replayed(r) => assert_eq!(r.id, queued),
        other => panic!("not a replay: {other:?}"),
    }
    let d = s.job(done).unwrap().unwrap();
    assert_eq!(d.state, JobState::Succeeded);
    assert_eq!(d.progress.unwrap().best_cost, Some(0.1234567890123));
    assert_eq!(
        s.job_result(done).unwrap().as_deref(),
        Some(r#"{"cuts":[]}"#)
    );
    // The release's running job has no lease: the first recovery takes it back.
    let r = s.job(running).unwrap().unwrap();
    assert_eq!(
        (r.state, r.attempts, r.lease_until),
        (JobState::Running, 1, None)
    );
    let back = s.recover_expired(3, Utc::now()).unwrap();
    assert_eq!((back.requeued, back.failed), (1, 0));
    assert_eq!(s.job(running).unwrap().unwrap().state, JobState::Queued);

    let st = s.session(stepped).unwrap().unwrap();
    assert_eq!(st.cuts_done, 2);
    assert_eq!(st.initial_cost, initial_cost);
    assert_eq!((st.work, st.rounds), (4200, 0));
    assert_eq!(st.reason, Some(StopReason::MaxCuts));
    assert_eq!(st.initial_metrics, json!({"cost": 12.3}));
    assert_eq!(
        st.belief,
        Some(Belief {
            surface: observed.clone(),
            var: Vec::new(),
            estimator: None,
            bias: Vec::new(),
            sensed: false,
        }),
        "the belief is the latest observation, to the bit"
    );
    let steps = s.session_steps(stepped).unwrap();
    assert_eq!(steps.len(), 2);
    assert_eq!(steps[1].observed, observed);
    assert_eq!(steps[0].next_cut, Some(cut(0.3)));
    assert_eq!(
        steps[0].estimate, None,
        "the release's steps had no estimate"
    );
    let f = s.session(fresh).unwrap().unwrap();
    assert_eq!(
        (f.cuts_done, f.next_cut, f.belief.clone()),
        (0, Some(cut(0.3)), None)
    );
    let initial = Belief {
        surface: vec![[9.0, 9.0, 9.0]],
        var: Vec::new(),
        estimator: None,
        bias: Vec::new(),
        sensed: false,
    };
    assert_eq!(f.feedback_state(|| initial.clone()).belief, initial);
    // The migrated session takes its next step.
    assert!(s
        .record_step(fresh, 0, &new_step(1, Some(cut(1.0)), None))
        .unwrap());
    drop(s);

    // Migrations ran once: a second open changes nothing.
    let s = SqliteStore::open(dir.path()).unwrap();
    assert_eq!(s.session(fresh).unwrap().unwrap().cuts_done, 1);
    drop(s);
    let c = rusqlite::Connection::open(dir.path().join("ablation.db")).unwrap();
    let v: u32 = c
        .pragma_query_value(None, "user_version", |r| r.get(0))
        .unwrap();
    assert_eq!(v, MIGRATIONS.len() as u32);
    assert_eq!(recorded(&c), names());
}

/// The audit table refuses updates and deletes, whoever connects.
#[test]
fn the_audit_log_is_append_only() {
    let dir = tempfile::tempdir().unwrap();
    let s = SqliteStore::open(dir.path()).unwrap();
    s.append_audit(&NewAudit {
        at: t0(),
        actor: Some("a".into()),
        client_ip: None,
        action: "submit_job".into(),
        target: None,
        status: 202,
    })
    .unwrap();
    drop(s);
    let c = rusqlite::Connection::open(dir.path().join("ablation.db")).unwrap();
    for sql in ["UPDATE audit SET status = 200", "DELETE FROM audit"] {
        let err = c.execute(sql, []).unwrap_err();
        assert!(err.to_string().contains("append-only"), "{sql}: {err}");
    }
    let n: i64 = c
        .query_row("SELECT COUNT(*) FROM audit", [], |r| r.get(0))
        .unwrap();
    assert_eq!(n, 1);
}

#[test]
fn a_database_of_a_newer_release_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    drop(SqliteStore::open(dir.path()).unwrap());
    let c = rusqlite::Connection::open(dir.path().join("ablation.db")).unwrap();
    c.pragma_update(None, "user_version", 99).unwrap();
    drop(c);
    let err = SqliteStore::open(dir.path()).err().expect("refused");
    assert!(err.to_string().contains("newer release"), "{err}");
}
