-- PostgreSQL migration 1: the schema SQLite reaches with its migrations 1 and 2, in
-- PostgreSQL's own types. Times are timestamptz; JSON is text, kept byte for byte (a
-- request body is compared as canonical text for idempotent replays, a plan result is
-- served as the worker wrote it, and jsonb would reorder keys and re-print floats).
--
-- jobs.owner is the instance id (a UUID made at start-up) of the process running the job;
-- jobs.lease_until is when its claim runs out unless renewed. Any instance may take back a
-- running job whose lease has expired; a finish from an owner that lost the job is refused.
CREATE TABLE jobs (
    seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    state TEXT NOT NULL,
    body TEXT NOT NULL,
    idempotency_key TEXT UNIQUE,
    created_at TIMESTAMPTZ NOT NULL,
    started_at TIMESTAMPTZ,
    finished_at TIMESTAMPTZ,
    progress TEXT,
    result TEXT,
    error TEXT,
    cancel_requested BOOLEAN NOT NULL DEFAULT FALSE,
    attempts INTEGER NOT NULL DEFAULT 0,
    owner TEXT,
    lease_until TIMESTAMPTZ
);
CREATE INDEX jobs_by_state ON jobs (state, seq);
CREATE INDEX jobs_running_by_lease ON jobs (lease_until) WHERE state = 'running';
CREATE INDEX jobs_running_by_owner ON jobs (owner) WHERE state = 'running';

CREATE TABLE sessions (
    seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    body TEXT NOT NULL,
    created_at TIMESTAMPTZ NOT NULL,
    updated_at TIMESTAMPTZ NOT NULL,
    cuts_done BIGINT NOT NULL,
    initial_cost DOUBLE PRECISION NOT NULL,
    initial_metrics TEXT NOT NULL,
    truth TEXT,
    next_cut TEXT,
    reason TEXT,
    predicted_cost DOUBLE PRECISION,
    work BIGINT NOT NULL DEFAULT 0,
    rounds BIGINT NOT NULL DEFAULT 0,
    belief TEXT
);
CREATE TABLE session_steps (
    session_id TEXT NOT NULL,
    step BIGINT NOT NULL,
    at TIMESTAMPTZ NOT NULL,
    cut TEXT NOT NULL,
    observed TEXT NOT NULL,
    metrics TEXT NOT NULL,
    next_cut TEXT,
    reason TEXT,
    predicted_cost DOUBLE PRECISION NOT NULL,
    work BIGINT NOT NULL,
    PRIMARY KEY (session_id, step)
);
