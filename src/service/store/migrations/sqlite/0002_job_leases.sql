-- Migration 2: who runs a job and until when.
--
-- jobs.owner is the instance id (a UUID made at start-up) of the process running the job;
-- jobs.lease_until is when its claim runs out unless renewed. Any instance may take back a
-- running job whose lease has expired; a finish from an owner that lost the job is refused.
-- Timestamps are RFC 3339 UTC text of fixed width, so they compare as text. A running row
-- the first release left has no lease: it counts as expired.
ALTER TABLE jobs ADD COLUMN owner TEXT;
ALTER TABLE jobs ADD COLUMN lease_until TEXT;
CREATE INDEX jobs_by_lease ON jobs (state, lease_until);
