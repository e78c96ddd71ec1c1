//! The outbox checks every backend runs (re-exported by [`super::suite`]).

use super::*;
use ablation_planner::service::store::{DeliveryState, DeliveryTarget, NewDelivery};

fn delivery(target: DeliveryTarget, n: u32) -> NewDelivery {
    NewDelivery {
        id: Uuid::new_v4(),
        target,
        format: (target == DeliveryTarget::Dicomweb).then(|| "seg".to_string()),
        url: format!("http://127.0.0.1:9/hook/{n}"),
        payload: format!("{{\"n\":{n}}}"),
    }
}

/// A running job claimed by `owner`.
fn running(s: &dyn Store, owner: Uuid) -> Uuid {
    let id = submit(s, json!({"n": 1}));
    let c = s
        .claim_next_job(lease(owner, t0() + Duration::seconds(30)), t0())
        .unwrap()
        .unwrap();
    assert_eq!(c.id, id);
    id
}

/// The deliveries a finish carries are written with it, due at its end, in order; a
/// finish the store refuses (a stale owner) writes none.
pub fn outbox_enqueues_with_the_finish(make: Make) {
    let f = make();
    let s = &*f.store;
    let owner = Uuid::new_v4();
    let id = running(s, owner);
    let owed = vec![
        delivery(DeliveryTarget::Webhook, 1),
        delivery(DeliveryTarget::Dicomweb, 2),
    ];
    let stale = Finish {
        deliveries: vec![delivery(DeliveryTarget::Webhook, 3)],
        ..finish(JobState::Succeeded, Some("{}"))
    };
    assert!(!s.finish_job(id, Uuid::new_v4(), &stale).unwrap());
    assert!(s.job_deliveries(id).unwrap().is_empty());
    let end = Finish {
        deliveries: owed.clone(),
        ..finish(JobState::Succeeded, Some("{}"))
    };
    assert!(s.finish_job(id, owner, &end).unwrap());
    let got = s.job_deliveries(id).unwrap();
    assert_eq!(got.len(), 2);
    for (g, want) in got.iter().zip(&owed) {
        assert_eq!(
            (g.id, g.target, &g.format, &g.url, &g.payload),
            (want.id, want.target, &want.format, &want.url, &want.payload)
        );
        assert_eq!(
            (g.job_id, g.state, g.attempts),
            (id, DeliveryState::Pending, 0)
        );
        assert_eq!((g.created_at, g.due_at), (end.finished_at, end.finished_at));
        assert_eq!(
            (g.owner, g.error.as_deref(), g.delivered_at),
            (None, None, None)
        );
    }
    assert!(got[0].seq < got[1].seq);
    // A second finish of the same job is refused and owes nothing more.
    assert!(!s.finish_job(id, owner, &end).unwrap());
    assert_eq!(s.job_deliveries(id).unwrap().len(), 2);
}

/// The oldest due row is claimed under a lease, an attempt counted at each claim; a failed
/// attempt records the answer and the next due time; a stale owner is refused; an expired
/// lease makes the row claimable again; the last attempt fails it for good.
pub fn outbox_claims_due_rows_under_a_lease(make: Make) {
    let f = make();
    let s = &*f.store;
    let job = Uuid::new_v4();
    let (a, b) = (
        delivery(DeliveryTarget::Webhook, 1),
        delivery(DeliveryTarget::Webhook, 2),
    );
    s.enqueue_deliveries(job, std::slice::from_ref(&b), t0() + Duration::seconds(10))
        .unwrap();
    s.enqueue_deliveries(job, std::slice::from_ref(&a), t0())
        .unwrap();
    let me = Uuid::new_v4();
    let at = |secs: i64| t0() + Duration::seconds(secs);
    // Nothing is due before its time; the earlier due goes first, whatever the order.
    assert!(s
        .claim_delivery(lease(me, at(30)), at(-1))
        .unwrap()
        .is_none());
    let c = s.claim_delivery(lease(me, at(30)), at(1)).unwrap().unwrap();
    assert_eq!((c.id, c.attempts, c.owner), (a.id, 1, Some(me)));
    assert_eq!(c.lease_until, Some(at(30)));
    // Leased, and the other is not due yet.
    assert!(s
        .claim_delivery(lease(me, at(30)), at(2))
        .unwrap()
        .is_none());
    // A failed attempt: back to pending, due later, the answer kept.
    assert!(!s
        .record_attempt(a.id, Uuid::new_v4(), "stale", Some(at(3)), at(2))
        .unwrap());
    assert!(s
        .record_attempt(a.id, me, "HTTP 500: boom", Some(at(4)), at(2))
        .unwrap());
    let now = &s.job_deliveries(job).unwrap()[1];
    assert_eq!(now.id, a.id);
    assert_eq!(
        (now.state, now.due_at, now.owner),
        (DeliveryState::Pending, at(4), None)
    );
    assert_eq!(now.error.as_deref(), Some("HTTP 500: boom"));
    assert!(s
        .claim_delivery(lease(me, at(30)), at(3))
        .unwrap()
        .is_none());
    let again = s.claim_delivery(lease(me, at(30)), at(4)).unwrap().unwrap();
    assert_eq!((again.id, again.attempts), (a.id, 2));
    assert!(!s.mark_delivered(a.id, Uuid::new_v4(), None, at(5)).unwrap());
    assert!(s.mark_delivered(a.id, me, Some("2.25.7"), at(5)).unwrap());
    assert!(!s.mark_delivered(a.id, me, None, at(5)).unwrap());
    let done = s.job_deliveries(job).unwrap();
    let done = done.iter().find(|d| d.id == a.id).expect("listed");
    assert_eq!(
        (done.state, done.sop_instance_uid.as_deref()),
        (DeliveryState::Delivered, Some("2.25.7"))
    );
    // The other: claimed by an owner that dies; claimable again once its lease is out.
    let dead = Uuid::new_v4();
    let c = s
        .claim_delivery(lease(dead, at(20)), at(10))
        .unwrap()
        .unwrap();
    assert_eq!((c.id, c.attempts), (b.id, 1));
    assert!(s
        .claim_delivery(lease(me, at(60)), at(19))
        .unwrap()
        .is_none());
    let taken = s
        .claim_delivery(lease(me, at(60)), at(21))
        .unwrap()
        .unwrap();
    assert_eq!((taken.id, taken.attempts, taken.owner), (b.id, 2, Some(me)));
    assert!(!s.mark_delivered(b.id, dead, None, at(22)).unwrap());
    // The last attempt: failed, settled, never claimed again.
    assert!(s
        .record_attempt(b.id, me, "no answer: connection refused", None, at(22))
        .unwrap());
    assert!(s
        .claim_delivery(lease(me, at(90)), at(80))
        .unwrap()
        .is_none());
    let rows = s.job_deliveries(job).unwrap();
    let (done, failed) = (&rows[1], &rows[0]);
    assert_eq!(
        (done.state, done.delivered_at, done.settled_at),
        (DeliveryState::Delivered, Some(at(5)), Some(at(5)))
    );
    // A delivered row keeps the answer of its last failed attempt.
    assert_eq!(done.error.as_deref(), Some("HTTP 500: boom"));
    assert_eq!(
        (failed.state, failed.settled_at, failed.delivered_at),
        (DeliveryState::Failed, Some(at(22)), None)
    );
    assert_eq!(
        failed.error.as_deref(),
        Some("no answer: connection refused")
    );
    assert_eq!(failed.attempts, 2);
}

/// Retention deletes settled deliveries (delivered or failed) settled before the cutoff,
/// never a pending one, however old.
pub fn outbox_retention_keeps_what_is_owed(make: Make) {
    let f = make();
    let s = &*f.store;
    let job = Uuid::new_v4();
    let ds: Vec<NewDelivery> = (0..3)
        .map(|n| delivery(DeliveryTarget::Webhook, n))
        .collect();
    s.enqueue_deliveries(job, &ds, t0()).unwrap();
    let me = Uuid::new_v4();
    let at = |secs: i64| t0() + Duration::seconds(secs);
    let first = s.claim_delivery(lease(me, at(30)), at(1)).unwrap().unwrap();
    assert!(s.mark_delivered(first.id, me, None, at(1)).unwrap());
    let second = s.claim_delivery(lease(me, at(30)), at(1)).unwrap().unwrap();
    assert!(s
        .record_attempt(second.id, me, "HTTP 410", None, at(2))
        .unwrap());
    assert_eq!(s.delete_settled_deliveries(at(1)).unwrap(), 0);
    assert_eq!(s.delete_settled_deliveries(at(3)).unwrap(), 2);
    let left = s.job_deliveries(job).unwrap();
    assert_eq!(left.len(), 1);
    assert_eq!(left[0].state, DeliveryState::Pending);
    let gone = s.delete_expired(t0() + Duration::days(365)).unwrap();
    assert_eq!(gone.deliveries, 0);
    assert_eq!(s.job_deliveries(job).unwrap().len(), 1);
}
