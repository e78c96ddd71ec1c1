//! The place for a delivery outbox: results the service owes other systems (a finished
//! plan posted to a hospital's endpoint), written in the same transaction as the change
//! that owes them, and delivered at least once by whichever instance claims the row.
//!
//! It is not built yet. When it is, it follows the job queue's shape and sits beside the
//! other concerns:
//! - a trait `Outbox` here (enqueue within a job's finish, claim the oldest due delivery
//!   under a lease, record an attempt with its next due time, mark delivered, retention),
//!   and `Store` gains it as a supertrait;
//! - one migration appended to [`super::MIGRATIONS`] (`NNNN_outbox`, a body per backend):
//!   a table `outbox (seq, id, target, payload, due_at, attempts, owner, lease_until,
//!   delivered_at, error)`;
//! - its rows read through [`super::rows`] like every other row;
//! - on PostgreSQL a `NOTIFY` on enqueue wakes the deliverer, as `ablation_jobs` wakes the
//!   workers ([`super::QueueEvent`]).
