//! The suite on PostgreSQL, and what only a shared store shows.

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

/// Wake-ups cross stores (instances) on one database: a submission, a claim, a cancel
/// and a finish on one reach another's subscriber, each with its job.
#[test]
fn wakeups_reach_the_other_instances() {
    use ablation_planner::service::store::QueueEvent;
    let Some(db) = super::pg::test_db("wakeups_reach_the_other_instances") else {
        return;
    };
    let stores = instances(&db, 2);
    let (tx, rx) = std::sync::mpsc::channel();
    let tx = std::sync::Mutex::new(tx);
    assert!(stores[0]
        .subscribe(Box::new(move |ev| {
            let _ = tx.lock().unwrap().send(ev);
        }))
        .unwrap());
    // Events come in commit order; wait (with a generous bound) for the one wanted.
    let expect = |want: QueueEvent| loop {
        match rx.recv_timeout(std::time::Duration::from_secs(30)) {
            Ok(ev) if ev == want => break,
            Ok(_) => continue,
            Err(e) => panic!("no {want:?}: {e}"),
        }
    };
    let b = &stores[1];
    let id = submit(&**b, json!({"n": 1}));
    expect(QueueEvent::Queued);
    let owner = Uuid::new_v4();
    let claimed = b
        .claim_next_job(lease(owner, t0() + Duration::seconds(30)), t0())
        .unwrap()
        .unwrap();
    assert_eq!(claimed.id, id);
    expect(QueueEvent::Changed(id));
    assert!(b.request_cancel(id).unwrap());
    expect(QueueEvent::CancelRequested(id));
    assert!(b
        .finish_job(id, owner, &finish(JobState::Cancelled, None))
        .unwrap());
    expect(QueueEvent::Changed(id));
    // A store without other instances has nothing to say.
    let dir = tempfile::tempdir().unwrap();
    let lone = ablation_planner::service::store::SqliteStore::open(dir.path()).unwrap();
    assert!(!lone.subscribe(Box::new(|_| {})).unwrap());
}

/// Deliveries enqueued in a finish on one instance wake another's subscriber, and
/// deliverers on four instances claiming at once take each due row once.
#[test]
fn deliveries_wake_other_instances_and_are_claimed_once() {
    use ablation_planner::service::store::{DeliveryTarget, NewDelivery, Outbox, QueueEvent};
    let Some(db) = super::pg::test_db("deliveries_wake_other_instances_and_are_claimed_once")
    else {
        return;
    };
    let stores = instances(&db, 4);
    let (tx, rx) = std::sync::mpsc::channel();
    let tx = std::sync::Mutex::new(tx);
    assert!(stores[0]
        .subscribe(Box::new(move |ev| {
            let _ = tx.lock().unwrap().send(ev);
        }))
        .unwrap());
    let b = &stores[1];
    let owner = Uuid::new_v4();
    let id = submit(&**b, json!({"n": 1}));
    b.claim_next_job(lease(owner, t0() + Duration::seconds(30)), t0())
        .unwrap()
        .unwrap();
    let owed: Vec<NewDelivery> = (0..40)
        .map(|n| NewDelivery {
            id: Uuid::new_v4(),
            target: DeliveryTarget::Webhook,
            format: None,
            url: format!("http://127.0.0.1:9/{n}"),
            payload: "{}".into(),
        })
        .collect();
    let end = Finish {
        deliveries: owed.clone(),
        ..finish(JobState::Succeeded, Some("{}"))
    };
    assert!(b.finish_job(id, owner, &end).unwrap());
    loop {
        match rx.recv_timeout(std::time::Duration::from_secs(30)) {
            Ok(QueueEvent::Delivery) => break,
            Ok(_) => continue,
            Err(e) => panic!("no delivery wake-up: {e}"),
        }
    }
    let now = end.finished_at;
    let claimed: Vec<Vec<Uuid>> = std::thread::scope(|sc| {
        let hs: Vec<_> = stores
            .iter()
            .map(|s| {
                sc.spawn(move || {
                    let me = Uuid::new_v4();
                    let mut got = Vec::new();
                    while let Some(d) = s
                        .claim_delivery(lease(me, now + Duration::seconds(30)), now)
                        .unwrap()
                    {
                        assert_eq!(d.owner, Some(me));
                        got.push(d.id);
                    }
                    got
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let mut all: Vec<Uuid> = claimed.into_iter().flatten().collect();
    all.sort();
    let mut want: Vec<Uuid> = owed.iter().map(|d| d.id).collect();
    want.sort();
    assert_eq!(all, want, "each delivery claimed exactly once");
}
