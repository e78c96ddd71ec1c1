-- Migration 1: the schema of the first release, unchanged. IF NOT EXISTS throughout, so a
-- database that release wrote (user_version 0, tables present) passes through untouched.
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
