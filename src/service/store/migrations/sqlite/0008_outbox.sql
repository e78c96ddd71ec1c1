-- Migration 8: the delivery outbox.
--
-- One row per delivery a job owes another system (a signed webhook, a DICOMweb store),
-- written in the transaction that finishes the job. A deliverer claims the oldest due
-- pending row under a lease (owner, lease_until), as workers claim jobs; a failed attempt
-- moves due_at on by the backoff and keeps the receiver's answer in error; after the last
-- attempt the row is 'failed'. The payload is fixed at enqueue, so every retry sends the
-- same bytes under the same id; a DICOMweb store keeps the SOP Instance UID the PACS stored. Times are RFC 3339 text, as everywhere in this store.
CREATE TABLE IF NOT EXISTS outbox (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    job_id TEXT NOT NULL,
    target TEXT NOT NULL,
    format TEXT,
    url TEXT NOT NULL,
    payload TEXT NOT NULL,
    state TEXT NOT NULL DEFAULT 'pending',
    created_at TEXT NOT NULL,
    due_at TEXT NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    owner TEXT,
    lease_until TEXT,
    delivered_at TEXT,
    sop_instance_uid TEXT,
    settled_at TEXT,
    error TEXT
);
CREATE INDEX IF NOT EXISTS outbox_due ON outbox (state, due_at, seq);
CREATE INDEX IF NOT EXISTS outbox_by_job ON outbox (job_id, seq);
