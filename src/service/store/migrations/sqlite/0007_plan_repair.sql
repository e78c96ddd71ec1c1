-- Migration 7: plan repair (replan: repair).
--
-- sessions.plan is the rest of the last plan after the cuts answered (JSON array of cuts),
-- which the next step repairs instead of planning from scratch; NULL where there is none
-- (replan: full, and every session stored before this migration: its next step plans in
-- full). session_steps.replanned says how a step's decision re-planned ("repair" or
-- "full", as JSON); NULL where it did not plan and in steps stored before.
ALTER TABLE sessions ADD COLUMN plan TEXT;
ALTER TABLE session_steps ADD COLUMN replanned TEXT;
