-- Migration 5: what each session step planned with when the session identifies the tissue.
--
-- session_steps.estimate is the tissue estimate of the decision (identify::EstimateReport as
-- JSON: beta, phi, their sds and the credible box). NULL for sessions without
-- identification and for steps stored before this migration.
ALTER TABLE session_steps ADD COLUMN estimate TEXT;
