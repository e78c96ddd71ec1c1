-- Migration 4: who submitted a job or created a session, and the audit log.
--
-- submitted_by is the name of the API key that made the row (NULL when the service runs
-- without keys, and for rows written before this migration). The audit table records who
-- (key name, client address) did what (submit_job, cancel_job, create_session, ...) to which
-- id, when, and the HTTP status; a trigger makes it append-only.
ALTER TABLE jobs ADD COLUMN submitted_by TEXT;
ALTER TABLE sessions ADD COLUMN submitted_by TEXT;
CREATE TABLE audit (
    seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    at TIMESTAMPTZ NOT NULL,
    actor TEXT,
    client_ip TEXT,
    action TEXT NOT NULL,
    target TEXT,
    status INTEGER NOT NULL
);
CREATE FUNCTION audit_append_only() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    RAISE EXCEPTION 'the audit log is append-only';
END
$$;
CREATE TRIGGER audit_append_only BEFORE UPDATE OR DELETE ON audit
    FOR EACH ROW EXECUTE FUNCTION audit_append_only();
