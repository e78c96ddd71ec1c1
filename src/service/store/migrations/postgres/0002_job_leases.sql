-- Migration 2: who runs a job and until when.
--
-- jobs.owner is the instance id (a UUID made at start-up) of the process running the job;
-- jobs.lease_until is when its claim runs out unless renewed. Any instance may take back a
-- running job whose lease has expired; a finish from an owner that lost the job is refused.
ALTER TABLE jobs ADD COLUMN owner TEXT;
ALTER TABLE jobs ADD COLUMN lease_until TIMESTAMPTZ;
CREATE INDEX jobs_running_by_lease ON jobs (lease_until) WHERE state = 'running';
CREATE INDEX jobs_running_by_owner ON jobs (owner) WHERE state = 'running';
