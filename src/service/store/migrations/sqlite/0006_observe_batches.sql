-- Migration 6: feedback that observes every n cuts (control.observe_every).
--
-- sessions.next_cuts is the batch of cuts to execute before the next observation (JSON
-- array of cuts; next_cut is its first); session_steps.cuts the batch a step executed and
-- session_steps.next_cuts the batch it decided. NULL where one cut is observed at a time
-- (every session and step stored before this migration).
ALTER TABLE sessions ADD COLUMN next_cuts TEXT;
ALTER TABLE session_steps ADD COLUMN cuts TEXT;
ALTER TABLE session_steps ADD COLUMN next_cuts TEXT;
