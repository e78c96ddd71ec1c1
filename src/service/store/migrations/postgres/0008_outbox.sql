-- Migration 8: the delivery outbox.
--
-- One row per delivery a job owes another system (a signed webhook, a DICOMweb store),
-- written in the transaction that finishes the job. A deliverer on any instance claims the
-- oldest due pending row under a lease (owner, lease_until, FOR UPDATE SKIP LOCKED), as
-- workers claim jobs; a failed attempt moves due_at on by the backoff and keeps the
-- receiver's answer in error; after the last attempt the row is 'failed'. The payload is
-- fixed at enqueue, so every retry sends the same bytes under the same id; a DICOMweb
-- store keeps the SOP Instance UID the PACS stored.
CREATE TABLE IF NOT EXISTS outbox (
    seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    job_id TEXT NOT NULL,
    target TEXT NOT NULL,
    format TEXT,
    url TEXT NOT NULL,
    payload TEXT NOT NULL,
    state TEXT NOT NULL DEFAULT 'pending',
    created_at TIMESTAMPTZ NOT NULL,
    due_at TIMESTAMPTZ NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    owner TEXT,
    lease_until TIMESTAMPTZ,
    delivered_at TIMESTAMPTZ,
    sop_instance_uid TEXT,
    settled_at TIMESTAMPTZ,
    error TEXT
);
CREATE INDEX IF NOT EXISTS outbox_due ON outbox (due_at, seq) WHERE state = 'pending';
CREATE INDEX IF NOT EXISTS outbox_by_job ON outbox (job_id, seq);
