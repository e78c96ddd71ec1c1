-- Migration 3 (access): who submitted a job or created a session, and the audit log.
--
-- submitted_by is the name of the API key that made the row (NULL when the service runs
-- without keys, and for rows written before this migration). The audit table records who
-- (key name, client address) did what (submit_job, cancel_job, create_session, ...) to which
-- id, when, and the HTTP status; triggers make it append-only.
ALTER TABLE jobs ADD COLUMN submitted_by TEXT;
ALTER TABLE sessions ADD COLUMN submitted_by TEXT;
CREATE TABLE audit (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    at TEXT NOT NULL,
    actor TEXT,
    client_ip TEXT,
    action TEXT NOT NULL,
    target TEXT,
    status INTEGER NOT NULL
);
CREATE TRIGGER audit_no_update BEFORE UPDATE ON audit
BEGIN
    SELECT RAISE(ABORT, 'the audit log is append-only');
END;
CREATE TRIGGER audit_no_delete BEFORE DELETE ON audit
BEGIN
    SELECT RAISE(ABORT, 'the audit log is append-only');
END;
