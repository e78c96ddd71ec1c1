-- Migration 3: what a feedback session believes between cuts.
--
-- rounds counts the decisions that ran the planner; belief is what the controller believes
-- between cuts (Belief as JSON). A session without a belief reads it as its latest observed
-- surface, or the problem's initial one before its first step (as SQLite's upgrade of the
-- first release's sessions leaves them).
ALTER TABLE sessions ADD COLUMN rounds BIGINT NOT NULL DEFAULT 0;
ALTER TABLE sessions ADD COLUMN belief TEXT;
UPDATE sessions SET belief = (
    SELECT '{"surface":' || observed || '}' FROM session_steps
    WHERE session_steps.session_id = sessions.id ORDER BY step DESC LIMIT 1
);
