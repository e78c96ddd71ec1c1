//! The behaviour every [`Store`] backend must show, written once over `Arc<dyn Store>`:
//! [`suite`] holds the checks, each a function of a maker of fresh, empty stores, and each
//! backend runs all of them through [`backend_tests!`] (a PostgreSQL backend adds one
//! `mod` below). Times are passed explicitly, so lease expiry needs no sleeping.
//! PostgreSQL runs when `ABLATION_TEST_DATABASE_URL` names a server (each check on a
//! database of its own); without it those checks say they are skipped and pass.
//!
//! Beside the suite, SQLite's own checks: the data-directory lock, corrupt rows named, and
//! the upgrade in place of a database the first release wrote.

#[path = "common/pg.rs"]
mod pg;

use std::any::Any;
use std::sync::Arc;

use ablation_planner::control::feedback::{Belief, FeedbackState};
use ablation_planner::control::StopReason;
use ablation_planner::model::Cut;
use ablation_planner::service::store::{
    Finish, JobState, Lease, NewAudit, NewJob, NewStep, ProgressSnapshot, Renewal, SessionRecord,
    StepRecord, Store, StoreError, Submitted,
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
        },
        next_cut: next,
        // Odd states hold a batch (observe_every above 1): it survives the store too.
        next_cuts: match next {
            Some(c) if cuts_done % 2 == 1 => vec![c, cut(0.25)],
            _ => Vec::new(),
        },
        reason,
        predicted_cost: 3.25,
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

pub mod suite {
    use super::*;

    /// The oldest queued job is claimed first, once, with its attempt counted and the
    /// lease set; nothing is left to claim after the last.
    pub fn claims_oldest_first(make: Make) {
        let f = make();
        let s = &*f.store;
        let (a, b) = (submit(s, json!({"n": 1})), submit(s, json!({"n": 2})));
        let owner = Uuid::new_v4();
        let l = lease(owner, t0() + Duration::seconds(30));
        let c = s.claim_next_job(l, t0()).unwrap().unwrap();
        assert_eq!(
            (c.id, c.state, c.attempts, c.owner, c.lease_until),
            (a, JobState::Running, 1, Some(owner), Some(l.until))
        );
        assert_eq!(c.started_at, Some(t0()));
        assert_eq!(c.body, json!({"n": 1}));
        assert_eq!(s.claim_next_job(l, t0()).unwrap().unwrap().id, b);
        assert!(s.claim_next_job(l, t0()).unwrap().is_none());
        let counts = s.job_counts().unwrap();
        assert_eq!(counts[&JobState::Running], 2);
        assert!(!counts.contains_key(&JobState::Queued));
    }

    /// A queue with `capacity` jobs waiting refuses one more; running ones do not count.
    pub fn honours_capacity(make: Make) {
        let f = make();
        let s = &*f.store;
        for n in 0..2 {
            assert!(matches!(
                s.submit_job(new_job(json!({ "n": n }), None), 2).unwrap(),
                Submitted::Created(_)
            ));
        }
        assert!(matches!(
            s.submit_job(new_job(json!({}), None), 2).unwrap(),
            Submitted::QueueFull
        ));
        s.claim_next_job(lease(Uuid::new_v4(), t0()), t0())
            .unwrap()
            .unwrap();
        assert!(matches!(
            s.submit_job(new_job(json!({}), None), 2).unwrap(),
            Submitted::Created(_)
        ));
    }

    /// The same key and body replay the first job; the same key with another body is a
    /// conflict; neither inserts anything.
    pub fn idempotency_keys(make: Make) {
        let f = make();
        let s = &*f.store;
        let body = json!({"scenario": "two-cut", "seed": 4, "planner": {"k_f": 0.1}});
        let Submitted::Created(a) = s.submit_job(new_job(body.clone(), Some("k")), 10).unwrap()
        else {
            panic!("first submission")
        };
        assert_eq!(a.idempotency_key.as_deref(), Some("k"));
        match s.submit_job(new_job(body, Some("k")), 10).unwrap() {
            Submitted::Replayed(r) => assert_eq!(r, a),
            other => panic!("not a replay: {other:?}"),
        }
        assert!(matches!(
            s.submit_job(new_job(json!({"scenario": "two-cut"}), Some("k")), 10)
                .unwrap(),
            Submitted::KeyConflict
        ));
        assert_eq!(s.list_jobs(None, 10, None).unwrap().len(), 1);
    }

    /// Newest first, pages by seq cursor, filtered by state.
    pub fn lists_pages_and_filters(make: Make) {
        let f = make();
        let s = &*f.store;
        let ids: Vec<Uuid> = (0..3).map(|n| submit(s, json!({ "n": n }))).collect();
        s.claim_next_job(lease(Uuid::new_v4(), t0()), t0())
            .unwrap()
            .unwrap();
        let page = s.list_jobs(None, 2, None).unwrap();
        assert_eq!(
            page.iter().map(|r| r.id).collect::<Vec<_>>(),
            [ids[2], ids[1]]
        );
        let rest = s.list_jobs(None, 2, Some(page[1].seq)).unwrap();
        assert_eq!(rest.iter().map(|r| r.id).collect::<Vec<_>>(), [ids[0]]);
        let running = s.list_jobs(Some(JobState::Running), 10, None).unwrap();
        assert_eq!(running.iter().map(|r| r.id).collect::<Vec<_>>(), [ids[0]]);
        assert!(s.job(Uuid::new_v4()).unwrap().is_none());
    }

    /// Progress writes store the snapshot and renew the lease; the lease keeper renews
    /// every lease of its owner and none of another's.
    pub fn progress_renews_the_lease(make: Make) {
        let f = make();
        let s = &*f.store;
        let (a, b) = (submit(s, json!({"n": 1})), submit(s, json!({"n": 2})));
        let (me, other) = (Uuid::new_v4(), Uuid::new_v4());
        s.claim_next_job(lease(me, t0() + Duration::seconds(30)), t0())
            .unwrap();
        s.claim_next_job(lease(other, t0() + Duration::seconds(30)), t0())
            .unwrap();
        let p = ProgressSnapshot {
            round: 1,
            nodes_expanded: 7,
            best_cost: None,
            cuts: 0,
            elapsed_s: 1.0,
        };
        let later = t0() + Duration::seconds(50);
        assert_eq!(
            s.update_progress(a, lease(me, later), &p).unwrap(),
            Renewal::Held {
                cancel_requested: false
            }
        );
        let rec = s.job(a).unwrap().unwrap();
        assert_eq!((rec.progress, rec.lease_until), (Some(p), Some(later)));
        let much_later = t0() + Duration::seconds(90);
        assert_eq!(s.renew_leases(lease(me, much_later)).unwrap(), 1);
        assert_eq!(s.job(a).unwrap().unwrap().lease_until, Some(much_later));
        assert_eq!(
            s.job(b).unwrap().unwrap().lease_until,
            Some(t0() + Duration::seconds(30))
        );
        // Expiry is per lease: at +60 s only `other`'s job is taken back.
        let r = s.recover_expired(3, t0() + Duration::seconds(60)).unwrap();
        assert_eq!((r.requeued, r.failed), (1, 0));
        assert_eq!(s.job(a).unwrap().unwrap().state, JobState::Running);
        assert_eq!(s.job(b).unwrap().unwrap().state, JobState::Queued);
    }

    /// A job whose lease expired goes back to the queue (not before), keeps its attempt,
    /// and fails once claimed `max_attempts` times.
    pub fn expired_leases_requeue_then_fail(make: Make) {
        let f = make();
        let s = &*f.store;
        let id = submit(s, json!({}));
        let mut now = t0();
        for attempt in 1..=3u32 {
            let owner = Uuid::new_v4();
            let c = s
                .claim_next_job(lease(owner, now + Duration::seconds(30)), now)
                .unwrap()
                .unwrap();
            assert_eq!((c.id, c.attempts), (id, attempt));
            let early = s.recover_expired(3, now + Duration::seconds(29)).unwrap();
            assert_eq!((early.requeued, early.failed), (0, 0), "lease still held");
            now += Duration::seconds(31);
            let r = s.recover_expired(3, now).unwrap();
            let rec = s.job(id).unwrap().unwrap();
            if attempt < 3 {
                assert_eq!((r.requeued, r.failed), (1, 0));
                assert_eq!(rec.state, JobState::Queued);
                assert_eq!(
                    (rec.owner, rec.lease_until, rec.started_at),
                    (None, None, None)
                );
                assert_eq!(rec.attempts, attempt);
            } else {
                assert_eq!((r.requeued, r.failed), (0, 1));
                assert_eq!(rec.state, JobState::Failed);
                assert_eq!(rec.finished_at, Some(now));
                assert!(rec.error.unwrap().contains("3 attempts"));
            }
        }
    }

    /// An owner that lost its job (lease expired, taken back, claimed by another) can
    /// neither renew, nor finish, nor hand it back; the new owner can.
    pub fn a_stale_owner_is_refused(make: Make) {
        let f = make();
        let s = &*f.store;
        let id = submit(s, json!({}));
        let (old, new) = (Uuid::new_v4(), Uuid::new_v4());
        s.claim_next_job(lease(old, t0() + Duration::seconds(30)), t0())
            .unwrap();
        let later = t0() + Duration::seconds(31);
        assert_eq!(s.recover_expired(3, later).unwrap().requeued, 1);
        // Taken back, not yet claimed: the old owner's finish is refused already.
        assert!(!s
            .finish_job(id, old, &finish(JobState::Succeeded, Some("{}")))
            .unwrap());
        let c = s
            .claim_next_job(lease(new, later + Duration::seconds(30)), later)
            .unwrap()
            .unwrap();
        assert_eq!((c.owner, c.attempts), (Some(new), 2));
        let p = ProgressSnapshot::default();
        assert_eq!(
            s.update_progress(id, lease(old, later), &p).unwrap(),
            Renewal::Lost
        );
        assert!(!s
            .finish_job(id, old, &finish(JobState::Succeeded, Some("{\"old\":1}")))
            .unwrap());
        assert!(!s.release_job(id, old).unwrap());
        assert_eq!(s.release_all(old).unwrap(), 0);
        assert!(s
            .finish_job(id, new, &finish(JobState::Succeeded, Some("{\"new\":1}")))
            .unwrap());
        let rec = s.job(id).unwrap().unwrap();
        assert_eq!(rec.state, JobState::Succeeded);
        assert_eq!((rec.owner, rec.lease_until), (None, None));
        assert_eq!(rec.progress, finish(JobState::Succeeded, None).progress);
        assert_eq!(s.job_result(id).unwrap().as_deref(), Some("{\"new\":1}"));
        // Finished: nobody finishes it again.
        assert!(!s
            .finish_job(id, new, &finish(JobState::Failed, None))
            .unwrap());
    }

    /// A shutdown hands a run back at once: queued again, lease released, the attempt not
    /// counted; `release_all` does it for every job of one owner.
    pub fn release_hands_jobs_back(make: Make) {
        let f = make();
        let s = &*f.store;
        let (a, b, c) = (
            submit(s, json!({})),
            submit(s, json!({})),
            submit(s, json!({})),
        );
        let (me, other) = (Uuid::new_v4(), Uuid::new_v4());
        let until = t0() + Duration::seconds(30);
        s.claim_next_job(lease(me, until), t0()).unwrap();
        s.claim_next_job(lease(me, until), t0()).unwrap();
        s.claim_next_job(lease(other, until), t0()).unwrap();
        assert!(s.release_job(a, me).unwrap());
        let rec = s.job(a).unwrap().unwrap();
        assert_eq!(
            (rec.state, rec.attempts, rec.owner, rec.lease_until),
            (JobState::Queued, 0, None, None)
        );
        assert!(!s.release_job(a, me).unwrap(), "queued already");
        assert_eq!(s.release_all(me).unwrap(), 1);
        assert_eq!(s.job(b).unwrap().unwrap().state, JobState::Queued);
        assert_eq!(s.job(c).unwrap().unwrap().state, JobState::Running);
    }

    /// Cancelling: a queued job at once (with its result, or without one and why); a
    /// running one by its flag, which its owner's next progress write sees.
    pub fn cancels_queued_and_running_jobs(make: Make) {
        let f = make();
        let s = &*f.store;
        let (a, b, c) = (
            submit(s, json!({})),
            submit(s, json!({})),
            submit(s, json!({})),
        );
        let now = t0() + Duration::seconds(1);
        assert!(!s.request_cancel(a).unwrap(), "not running");
        assert!(s
            .cancel_queued(a, Some("{\"cuts\":[]}"), None, now)
            .unwrap());
        let rec = s.job(a).unwrap().unwrap();
        assert_eq!(
            (rec.state, rec.cancel_requested, rec.finished_at),
            (JobState::Cancelled, true, Some(now))
        );
        assert_eq!(s.job_result(a).unwrap().as_deref(), Some("{\"cuts\":[]}"));
        assert!(!s.cancel_queued(a, Some("{}"), None, now).unwrap());
        assert!(s
            .cancel_queued(b, None, Some("cannot be planned"), now)
            .unwrap());
        let rec = s.job(b).unwrap().unwrap();
        assert_eq!(rec.error.as_deref(), Some("cannot be planned"));
        assert_eq!(s.job_result(b).unwrap(), None);

        let owner = Uuid::new_v4();
        let l = lease(owner, t0() + Duration::seconds(30));
        assert_eq!(s.claim_next_job(l, t0()).unwrap().unwrap().id, c);
        assert!(
            !s.cancel_queued(c, Some("{}"), None, now).unwrap(),
            "running"
        );
        assert!(s.request_cancel(c).unwrap());
        assert!(s.job(c).unwrap().unwrap().cancel_requested);
        assert_eq!(
            s.update_progress(c, l, &ProgressSnapshot::default())
                .unwrap(),
            Renewal::Held {
                cancel_requested: true
            }
        );
        assert!(s
            .finish_job(c, owner, &finish(JobState::Cancelled, Some("{\"best\":1}")))
            .unwrap());
        assert_eq!(s.job(c).unwrap().unwrap().state, JobState::Cancelled);
        assert!(!s.request_cancel(c).unwrap(), "finished");
    }

    /// An owner learns of the cancels requested for its running jobs (made on any
    /// instance), and only of those.
    pub fn cancel_requests_reach_the_owner(make: Make) {
        let f = make();
        let s = &*f.store;
        let (a, b, c) = (
            submit(s, json!({})),
            submit(s, json!({})),
            submit(s, json!({})),
        );
        let (me, other) = (Uuid::new_v4(), Uuid::new_v4());
        let until = t0() + Duration::seconds(30);
        s.claim_next_job(lease(me, until), t0()).unwrap();
        s.claim_next_job(lease(me, until), t0()).unwrap();
        s.claim_next_job(lease(other, until), t0()).unwrap();
        assert!(s.cancel_requests(me).unwrap().is_empty());
        assert!(s.request_cancel(b).unwrap());
        assert!(s.request_cancel(c).unwrap());
        assert_eq!(s.cancel_requests(me).unwrap(), [b]);
        assert_eq!(s.cancel_requests(other).unwrap(), [c]);
        assert!(s
            .finish_job(b, me, &finish(JobState::Cancelled, Some("{}")))
            .unwrap());
        assert!(s.cancel_requests(me).unwrap().is_empty(), "finished");
        assert_eq!(s.job(a).unwrap().unwrap().state, JobState::Running);
    }

    /// Sessions round-trip; a step is recorded only from the cut count it started from and
    /// only while the session goes on (optimistic concurrency).
    pub fn sessions_record_steps_optimistically(make: Make) {
        let f = make();
        let s = &*f.store;
        let rec = new_session();
        s.insert_session(&rec).unwrap();
        assert_eq!(s.session(rec.id).unwrap().as_ref(), Some(&rec));
        assert_eq!(
            rec.feedback_state(|| unreachable!()),
            state(0, Some(cut(0.0)), None)
        );
        assert!(s.session(Uuid::new_v4()).unwrap().is_none());

        let one = new_step(1, Some(cut(1.0)), None);
        assert!(s.record_step(rec.id, 0, &one).unwrap());
        assert!(
            !s.record_step(rec.id, 0, &one).unwrap(),
            "a stale cuts_done is refused"
        );
        let now = s.session(rec.id).unwrap().unwrap();
        assert_eq!(now.feedback_state(|| unreachable!()), one.state);
        assert_eq!(now.updated_at, one.step.at);
        assert_eq!(now.truth, one.truth);
        assert_eq!(now.created_at, rec.created_at);

        let two = new_step(2, None, Some(StopReason::Converged));
        let two = NewStep { truth: None, ..two };
        assert!(s.record_step(rec.id, 1, &two).unwrap());
        let done = s.session(rec.id).unwrap().unwrap();
        assert_eq!(done.reason, Some(StopReason::Converged));
        assert_eq!(done.truth, one.truth, "no truth given: the last one stays");
        let three = new_step(3, None, Some(StopReason::MaxCuts));
        assert!(
            !s.record_step(rec.id, 2, &three).unwrap(),
            "a done session takes no step"
        );
        assert_eq!(s.session_steps(rec.id).unwrap(), [one.step, two.step]);

        assert_eq!(s.session_count().unwrap(), 1);
        assert!(s.delete_session(rec.id).unwrap());
        assert!(!s.delete_session(rec.id).unwrap());
        assert!(s.session_steps(rec.id).unwrap().is_empty());
        assert_eq!(s.session_count().unwrap(), 0);
        s.ping().unwrap();
    }

    /// Jobs and sessions keep the name of the key that made them; the audit log appends
    /// and pages oldest first after a cursor, and refuses to be rewritten.
    pub fn records_who_and_keeps_an_audit_log(make: Make) {
        let f = make();
        let s = &*f.store;
        let mut job = new_job(json!({"n": 1}), None);
        job.submitted_by = Some("robot-1".into());
        let Submitted::Created(rec) = s.submit_job(job, 10).unwrap() else {
            panic!("not created");
        };
        assert_eq!(rec.submitted_by.as_deref(), Some("robot-1"));
        assert_eq!(
            s.job(rec.id).unwrap().unwrap().submitted_by.as_deref(),
            Some("robot-1")
        );
        let anon = submit(s, json!({"n": 2}));
        let listed = s.list_jobs(None, 10, None).unwrap();
        let by: Vec<_> = listed
            .iter()
            .map(|j| (j.id, j.submitted_by.clone()))
            .collect();
        assert_eq!(by, vec![(anon, None), (rec.id, Some("robot-1".into()))]);
        let mut sess = new_session();
        sess.submitted_by = Some("robot-2".into());
        s.insert_session(&sess).unwrap();
        assert_eq!(s.session(sess.id).unwrap().unwrap(), sess);

        assert!(s.audit_log(10, None).unwrap().is_empty());
        let entry = |n: i64, actor: Option<&str>| NewAudit {
            at: t0() + Duration::seconds(n),
            actor: actor.map(String::from),
            client_ip: Some("127.0.0.1".into()),
            action: if n % 2 == 0 {
                "submit_job"
            } else {
                "cancel_job"
            }
            .into(),
            target: Some(format!("target-{n}")),
            status: 200 + n as u16,
        };
        for n in 0..5 {
            s.append_audit(&entry(n, if n == 3 { None } else { Some("a") }))
                .unwrap();
        }
        let first = s.audit_log(2, None).unwrap();
        assert_eq!(
            first.iter().map(|e| e.entry.clone()).collect::<Vec<_>>(),
            vec![entry(0, Some("a")), entry(1, Some("a"))]
        );
        let second = s.audit_log(2, Some(first[1].seq)).unwrap();
        assert_eq!(second[0].entry, entry(2, Some("a")));
        assert_eq!(second[1].entry, entry(3, None));
        let last = s.audit_log(2, Some(second[1].seq)).unwrap();
        assert_eq!(last.len(), 1);
        assert_eq!(last[0].entry, entry(4, Some("a")));
        assert!(s.audit_log(2, Some(last[0].seq)).unwrap().is_empty());
        assert!(first[0].seq < first[1].seq && second[1].seq < last[0].seq);
    }

    /// Appends from several threads while a reader tails the log by cursor: the reader sees
    /// every entry exactly once (a cursor never skips a row that commits late).
    pub fn audit_tail_loses_nothing_under_concurrent_appends(make: Make) {
        const WRITERS: usize = 4;
        const EACH: usize = 40;
        let f = make();
        let s = &*f.store;
        let seen: Vec<String> = std::thread::scope(|sc| {
            for w in 0..WRITERS {
                sc.spawn(move || {
                    for n in 0..EACH {
                        s.append_audit(&NewAudit {
                            at: t0(),
                            actor: None,
                            client_ip: None,
                            action: "submit_job".into(),
                            target: Some(format!("{w}-{n}")),
                            status: 202,
                        })
                        .unwrap();
                    }
                });
            }
            let reader = sc.spawn(move || {
                let (mut seen, mut after) = (Vec::new(), None);
                // Bounded by rounds, not time: the writers finish, so the tail catches up.
                for _ in 0..1_000_000 {
                    let page = s.audit_log(7, after).unwrap();
                    if let Some(last) = page.last() {
                        after = Some(last.seq);
                    }
                    seen.extend(page.into_iter().filter_map(|e| e.entry.target));
                    if seen.len() >= WRITERS * EACH {
                        break;
                    }
                    std::thread::yield_now();
                }
                seen
            });
            reader.join().unwrap()
        });
        let mut want: Vec<String> = (0..WRITERS)
            .flat_map(|w| (0..EACH).map(move |n| format!("{w}-{n}")))
            .collect();
        let mut got = seen.clone();
        want.sort();
        got.sort();
        assert_eq!(got, want, "the tail skipped or repeated entries");
    }

    /// Steps page in order after a step number; the last step is the latest one; the
    /// count is the steps recorded.
    pub fn steps_page_after_a_step(make: Make) {
        let f = make();
        let s = &*f.store;
        let rec = new_session();
        s.insert_session(&rec).unwrap();
        assert!(s.last_session_step(rec.id).unwrap().is_none());
        assert_eq!(s.session_step_count(rec.id).unwrap(), 0);
        assert!(s.session_steps_page(rec.id, 0, 10).unwrap().is_empty());
        let steps: Vec<_> = (1..=5)
            .map(|k| new_step(k, Some(cut(k as f64)), None))
            .collect();
        for (k, st) in steps.iter().enumerate() {
            assert!(s.record_step(rec.id, k, st).unwrap());
        }
        let page = s.session_steps_page(rec.id, 1, 2).unwrap();
        assert_eq!(page, [steps[1].step.clone(), steps[2].step.clone()]);
        assert_eq!(
            s.session_steps_page(rec.id, 4, 10).unwrap(),
            [steps[4].step.clone()]
        );
        assert!(s.session_steps_page(rec.id, 5, 10).unwrap().is_empty());
        assert_eq!(
            s.last_session_step(rec.id).unwrap(),
            Some(steps[4].step.clone())
        );
        assert!(s.last_session_step(Uuid::new_v4()).unwrap().is_none());
        assert_eq!(s.session_step_count(rec.id).unwrap(), 5);
        assert_eq!(s.session_step_count(Uuid::new_v4()).unwrap(), 0);
    }

    /// Retention deletes jobs finished before the cutoff and sessions idle since before it,
    /// steps and all; never a queued or running job, nothing newer; twice is harmless.
    pub fn retention_deletes_only_what_expired(make: Make) {
        let f = make();
        let s = &*f.store;
        let (done, failed, running, queued) = (
            submit(s, json!({"n": 1})),
            submit(s, json!({"n": 2})),
            submit(s, json!({"n": 3})),
            submit(s, json!({"n": 4})),
        );
        let me = Uuid::new_v4();
        let until = t0() + Duration::days(30);
        for _ in 0..3 {
            s.claim_next_job(lease(me, until), t0()).unwrap();
        }
        assert!(s
            .finish_job(done, me, &finish(JobState::Succeeded, Some("{}")))
            .unwrap());
        assert!(s
            .finish_job(failed, me, &finish(JobState::Failed, None))
            .unwrap());
        let late = submit(s, json!({"n": 5}));
        assert!(s
            .cancel_queued(late, Some("{}"), None, t0() + Duration::hours(2))
            .unwrap());
        let idle = new_session();
        s.insert_session(&idle).unwrap();
        assert!(s
            .record_step(idle.id, 0, &new_step(1, Some(cut(1.0)), None))
            .unwrap());
        let fresh = SessionRecord {
            id: Uuid::new_v4(),
            created_at: t0() + Duration::hours(2),
            updated_at: t0() + Duration::hours(2),
            ..new_session()
        };
        s.insert_session(&fresh).unwrap();

        let cutoff = t0() + Duration::hours(1);
        let gone = s.delete_expired(cutoff).unwrap();
        assert_eq!((gone.jobs, gone.sessions), (2, 1));
        assert!(s.job(done).unwrap().is_none());
        assert!(s.job(failed).unwrap().is_none());
        assert!(s.job_result(done).unwrap().is_none());
        assert_eq!(s.job(running).unwrap().unwrap().state, JobState::Running);
        assert_eq!(s.job(queued).unwrap().unwrap().state, JobState::Queued);
        assert_eq!(s.job(late).unwrap().unwrap().state, JobState::Cancelled);
        assert!(s.session(idle.id).unwrap().is_none());
        assert!(s.session_steps(idle.id).unwrap().is_empty());
        assert!(s.session(fresh.id).unwrap().is_some());
        let again = s.delete_expired(cutoff).unwrap();
        assert_eq!((again.jobs, again.sessions), (0, 0));
        // Even long past its creation, a running job stays.
        let much_later = s.delete_expired(t0() + Duration::days(365)).unwrap();
        assert_eq!((much_later.jobs, much_later.sessions), (1, 1));
        assert_eq!(s.job(running).unwrap().unwrap().state, JobState::Running);
        assert_eq!(s.job(queued).unwrap().unwrap().state, JobState::Queued);
    }
}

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
        );
    };
}

mod postgres {
    use super::*;
    use ablation_planner::service::store::PostgresStore;

    /// A maker of stores on one fresh database each (dropped with the fixture).
    fn makers(test: &str) -> Option<impl Fn() -> Fixture> {
        if !super::pg::available(test) {
            return None;
        }
        let test = test.to_string();
        Some(move || {
            let db = super::pg::test_db(&test).expect("the URL was set a moment ago");
            let store = PostgresStore::connect(&db.url, 4).unwrap();
            Fixture {
                store: Arc::new(store),
                _keep: Box::new(db),
            }
        })
    }

    all_checks!(makers);

    /// Instances as several stores (pools) on one database, started at once: the
    /// migration runs once, under its lock.
    fn instances(db: &super::pg::TestDb, n: usize) -> Vec<Arc<PostgresStore>> {
        let handles: Vec<_> = (0..n)
            .map(|_| {
                let url = db.url.clone();
                std::thread::spawn(move || PostgresStore::connect(&url, 4).map(Arc::new))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap().unwrap())
            .collect()
    }

    /// Four instances claim from one queue at once: every job is claimed exactly once.
    #[test]
    fn concurrent_claims_take_each_job_once() {
        let Some(db) = super::pg::test_db("concurrent_claims_take_each_job_once") else {
            return;
        };
        let stores = instances(&db, 4);
        let ids: Vec<Uuid> = (0..60)
            .map(|n| submit(&*stores[0], json!({ "n": n })))
            .collect();
        let claimed: Vec<Vec<Uuid>> = std::thread::scope(|sc| {
            let hs: Vec<_> = stores
                .iter()
                .map(|s| {
                    sc.spawn(move || {
                        let owner = Uuid::new_v4();
                        let mut got = Vec::new();
                        while let Some(r) = s
                            .claim_next_job(lease(owner, t0() + Duration::seconds(30)), t0())
                            .unwrap()
                        {
                            assert_eq!(r.owner, Some(owner));
                            got.push(r.id);
                        }
                        got
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let mut all: Vec<Uuid> = claimed.concat();
        all.sort();
        let mut want = ids.clone();
        want.sort();
        assert_eq!(all, want, "each job claimed once");
        let row = db
            .client()
            .query_one(
                "SELECT COUNT(*), COUNT(DISTINCT version), MAX(version) FROM ablation_schema",
                &[],
            )
            .unwrap();
        let (rows, distinct, last): (i64, i64, i32) = (row.get(0), row.get(1), row.get(2));
        // Every migration ran exactly once, however many instances raced to open the store.
        assert_eq!(
            (rows, distinct),
            (i64::from(last), i64::from(last)),
            "migrated once"
        );
    }

    /// The same idempotency key submitted on several instances at once makes one job;
    /// the others replay it.
    #[test]
    fn idempotency_keys_are_unique_across_instances() {
        let Some(db) = super::pg::test_db("idempotency_keys_are_unique_across_instances") else {
            return;
        };
        let stores = instances(&db, 4);
        let body = json!({"scenario": "two-cut", "seed": 9});
        for round in 0..10 {
            let key = format!("key-{round}");
            let outcomes: Vec<Submitted> = std::thread::scope(|sc| {
                let hs: Vec<_> = stores
                    .iter()
                    .map(|s| {
                        let (key, body) = (key.clone(), body.clone());
                        sc.spawn(move || s.submit_job(new_job(body, Some(&key)), 100).unwrap())
                    })
                    .collect();
                hs.into_iter().map(|h| h.join().unwrap()).collect()
            });
            let created: Vec<Uuid> = outcomes
                .iter()
                .filter_map(|o| match o {
                    Submitted::Created(r) => Some(r.id),
                    _ => None,
                })
                .collect();
            assert_eq!(created.len(), 1, "{outcomes:?}");
            for o in &outcomes {
                match o {
                    Submitted::Created(_) => {}
                    Submitted::Replayed(r) => assert_eq!(r.id, created[0]),
                    other => panic!("{other:?}"),
                }
            }
        }
        assert_eq!(stores[1].list_jobs(None, 100, None).unwrap().len(), 10);
    }

    /// A database a newer release migrated is refused, naming the versions.
    #[test]
    fn a_database_of_a_newer_release_is_refused() {
        let Some(db) = super::pg::test_db("pg_a_database_of_a_newer_release_is_refused") else {
            return;
        };
        drop(PostgresStore::connect(&db.url, 2).unwrap());
        db.client()
            .execute("INSERT INTO ablation_schema (version) VALUES (99)", &[])
            .unwrap();
        let err = PostgresStore::connect(&db.url, 2).err().expect("refused");
        assert!(matches!(err, StoreError::Conflict(_)), "{err}");
        assert!(err.to_string().contains("99"), "{err}");
    }
}

mod sqlite {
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
        let m1 = include_str!("../src/service/store/migrations/0001_initial.sql");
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
        let progress = r#"{"round":3,"nodes_expanded":900,"best_cost":0.1234567890123,"cuts":4,"elapsed_s":1.5}"#;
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
        assert_eq!(v, 5);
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
}
