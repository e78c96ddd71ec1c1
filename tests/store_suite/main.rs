//! The behaviour every [`Store`] backend must show, written once over `Arc<dyn Store>`:
//! [`suite`] holds the checks, each a function of a maker of fresh, empty stores, and each
//! backend runs all of them through [`backend_tests!`] (a PostgreSQL backend adds one
//! `mod` below). Times are passed explicitly, so lease expiry needs no sleeping.
//! PostgreSQL runs when `ABLATION_TEST_DATABASE_URL` names a server (each check on a
//! database of its own); without it those checks say they are skipped and pass.
//!
//! Beside the suite, SQLite's own checks: the data-directory lock, corrupt rows named, and
//! the upgrade in place of a database the first release wrote.

#[path = "../common/pg.rs"]
mod pg;

use std::any::Any;
use std::sync::Arc;

use ablation_planner::control::feedback::{Belief, FeedbackState};
use ablation_planner::control::{Replan, StopReason};
use ablation_planner::model::Cut;
use ablation_planner::service::store::{
    AuditLog, Finish, JobQueue, JobReads, JobState, Lease, NewAudit, NewJob, NewStep,
    ProgressSnapshot, Renewal, SessionRecord, SessionStore, StepRecord, Store, StoreError,
    Submitted, MIGRATIONS,
};
use chrono::{DateTime, Duration, TimeZone, Utc};
use serde_json::{json, Value};
use uuid::Uuid;

/// A fresh store and whatever must live as long as it (a temporary directory).
pub struct Fixture {
    pub store: Arc<dyn Store>,
    pub _keep: Box<dyn Any>,
}

pub type Make<'a> = &'a dyn Fn() -> Fixture;

/// Runs every check of [`suite`] against the backend `make` gives (None: skipped).
macro_rules! backend_tests {
    ($make:path; $($check:ident),* $(,)?) => {
        $(
            #[test]
            fn $check() {
                if let Some(make) = $make(stringify!($check)) {
                    super::suite::$check(&make);
                }
            }
        )*
    };
}

fn t0() -> DateTime<Utc> {
    Utc.with_ymd_and_hms(2030, 1, 1, 12, 0, 0).unwrap()
}

fn new_job(body: Value, key: Option<&str>) -> NewJob {
    NewJob {
        id: Uuid::new_v4(),
        body,
        idempotency_key: key.map(String::from),
        created_at: t0(),
        submitted_by: None,
    }
}

fn submit(s: &dyn Store, body: Value) -> Uuid {
    match s.submit_job(new_job(body, None), 100).unwrap() {
        Submitted::Created(r) => r.id,
        other => panic!("not created: {other:?}"),
    }
}

fn lease(owner: Uuid, until: DateTime<Utc>) -> Lease {
    Lease { owner, until }
}

fn finish(state: JobState, result: Option<&str>) -> Finish {
    Finish {
        state,
        result: result.map(String::from),
        error: None,
        progress: Some(ProgressSnapshot {
            round: 2,
            nodes_expanded: 40,
            best_cost: Some(1.5),
            cuts: 3,
            elapsed_s: 0.25,
        }),
        finished_at: t0() + Duration::seconds(5),
        deliveries: Vec::new(),
    }
}

fn cut(x: f64) -> Cut {
    Cut {
        x,
        y: 0.0,
        theta_x: 0.1,
        theta_y: 0.0,
        power: 3.0,
    }
}

fn state(cuts_done: usize, next: Option<Cut>, reason: Option<StopReason>) -> FeedbackState {
    FeedbackState {
        cuts_done,
        initial_cost: 12.5,
        work: 100 * (cuts_done as u64 + 1),
        rounds: cuts_done + 1,
        belief: Belief {
            surface: vec![[0.0, 0.0, -0.1 * cuts_done as f64], [0.5, 0.0, 0.1]],
            var: vec![0.0, 1e-4 * cuts_done as f64],
            // The tissue estimator travels inside the belief.
            estimator: (cuts_done > 0).then(|| {
                ablation_planner::control::identify::Estimator::new(
                    ablation_planner::model::Tissue::default(),
                    0.2,
                    Some(0.01),
                )
            }),
            // So does the share of each sd that comes from the tissue estimate.
            bias: vec![0.0, 1e-3 * cuts_done as f64],
            sensed: false,
        },
        next_cut: next,
        // Odd states hold a batch (observe_every above 1): it survives the store too.
        next_cuts: match next {
            Some(c) if cuts_done % 2 == 1 => vec![c, cut(0.25)],
            _ => Vec::new(),
        },
        reason,
        predicted_cost: 3.25,
        // Even states keep the rest of a plan (replan: repair): it survives the store too.
        plan: if cuts_done > 0 && cuts_done.is_multiple_of(2) {
            vec![cut(0.5), cut(0.75)]
        } else {
            Vec::new()
        },
        // Not stored on the session: the step records it.
        replanned: None,
        model_check: Default::default(),
    }
}

fn new_step(k: usize, next: Option<Cut>, reason: Option<StopReason>) -> NewStep {
    let st = state(k, next, reason);
    NewStep {
        step: StepRecord {
            step: k,
            at: t0() + Duration::seconds(k as i64),
            cut: cut(k as f64),
            observed: st.belief.surface.clone(),
            metrics: json!({"cost": 1.0 / k as f64, "mse": null}),
            next_cut: st.next_cut,
            reason: st.reason,
            predicted_cost: st.predicted_cost,
            work: 100,
            estimate: st.estimate(),
            cuts: if k.is_multiple_of(2) {
                vec![cut(k as f64), cut(k as f64 + 0.5)]
            } else {
                Vec::new()
            },
            next_cuts: st.next_cuts.clone(),
            replanned: match k % 3 {
                0 => None,
                1 => Some(Replan::Repair),
                _ => Some(Replan::Full),
            },
        },
        state: st,
        truth: Some(vec![[0.0, 0.0, -(k as f64)]]),
    }
}

fn new_session() -> SessionRecord {
    SessionRecord::new(
        Uuid::new_v4(),
        json!({"scenario": "square-well", "plant": {"beta": 3.0, "phi": 2.0}}),
        t0(),
        json!({"cost": 12.5, "histogram": {"edges": [0.0], "counts": []}}),
        state(0, Some(cut(0.0)), None),
        Some(vec![[0.0, 0.0, 0.0]]),
    )
}

mod outbox;
mod suite;

/// The checks every backend runs.
macro_rules! all_checks {
    ($make:path) => {
        backend_tests!($make;
            claims_oldest_first,
            honours_capacity,
            idempotency_keys,
            lists_pages_and_filters,
            progress_renews_the_lease,
            expired_leases_requeue_then_fail,
            a_stale_owner_is_refused,
            release_hands_jobs_back,
            cancels_queued_and_running_jobs,
            cancel_requests_reach_the_owner,
            sessions_record_steps_optimistically,
            records_who_and_keeps_an_audit_log,
            audit_tail_loses_nothing_under_concurrent_appends,
            steps_page_after_a_step,
            retention_deletes_only_what_expired,
            outbox_enqueues_with_the_finish,
            outbox_claims_due_rows_under_a_lease,
            outbox_retention_keeps_what_is_owed,
        );
    };
}

mod legacy;
mod postgres;
mod sqlite;

/// The names of every migration, in order: what `ablation_schema` holds once migrated.
pub fn names() -> Vec<(i64, String)> {
    MIGRATIONS
        .iter()
        .map(|m| (i64::from(m.version), m.name.to_string()))
        .collect()
}

/// What a SQLite database's `ablation_schema` records.
pub fn recorded(c: &rusqlite::Connection) -> Vec<(i64, String)> {
    c.prepare("SELECT version, name FROM ablation_schema ORDER BY version")
        .unwrap()
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap()
}
