//! The checks every backend runs, each a function of a maker of fresh, empty stores.

pub use super::outbox::*;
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
    let Submitted::Created(a) = s.submit_job(new_job(body.clone(), Some("k")), 10).unwrap() else {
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
