-- Migration 3: what a feedback session believes between cuts.
--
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
