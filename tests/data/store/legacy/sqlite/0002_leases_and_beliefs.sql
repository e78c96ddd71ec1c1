-- Migration 2: who runs a job and until when, and what a feedback session believes.
--
-- jobs.owner is the instance id (a UUID made at start-up) of the process running the job;
-- jobs.lease_until is when its claim runs out unless renewed. Any instance may take back a
-- running job whose lease has expired; a finish from an owner that lost the job is refused.
-- Timestamps are RFC 3339 UTC text of fixed width, so they compare as text. A running row
-- the first release left has no lease: it counts as expired.
ALTER TABLE jobs ADD COLUMN owner TEXT;
ALTER TABLE jobs ADD COLUMN lease_until TEXT;
CREATE INDEX jobs_by_lease ON jobs (state, lease_until);

-- The feedback controller's state (control::feedback::FeedbackState) is a session's
-- columns; two are new. rounds counts the decisions that ran the planner (0 for older
-- sessions, as the state's own default). belief is what the controller believes between
-- cuts (Belief as JSON). The first release kept no belief: it was the latest observed
-- surface, which is what a session with steps gets here; one without a step keeps NULL,
-- which reads as the problem's initial surface.
ALTER TABLE sessions ADD COLUMN rounds INTEGER NOT NULL DEFAULT 0;
ALTER TABLE sessions ADD COLUMN belief TEXT;
UPDATE sessions SET belief = (
    SELECT json_object('surface', json(observed)) FROM session_steps
    WHERE session_steps.session_id = sessions.id ORDER BY step DESC LIMIT 1
);
