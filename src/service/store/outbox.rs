//! The delivery outbox: results the service owes other systems (a signed webhook to a
//! planning tool, the DICOM exports to a PACS), written in the same transaction as the
//! change that owes them ([`super::JobQueue::finish_job`] takes them in its [`Finish`]),
//! and delivered at least once by whichever instance claims the row.
//!
//! It follows the job queue's shape: a row is `pending` until a deliverer claims the
//! oldest due one under a lease (`owner`, `lease_until`; an attempt is counted at the
//! claim, so one cut short by a crash counts too, and the row is claimable again once the
//! lease runs out). A failed attempt records the receiver's answer and the next due time
//! (the backoff); the last one leaves the row `failed`; a 2xx leaves it `delivered`. The
//! payload is fixed at enqueue: every retry sends the same bytes under the same id.
//!
//! The table is `outbox` (migration `0008_outbox`); its rows are read through
//! [`super::rows`]. On PostgreSQL the insert sends `delivery` on the queue's channel, so a
//! deliverer on any instance wakes at the commit ([`super::QueueEvent::Delivery`]);
//! polling is the safety net.
//!
//! [`Finish`]: super::Finish

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use uuid::Uuid;

use super::{Lease, StoreResult};

/// Where a delivery goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeliveryTarget {
    /// A POST of the job's view to the job's `callback.url`, signed (Standard Webhooks).
    Webhook,
    /// A STOW-RS of one DICOM export to the server's `--dicomweb-url`.
    Dicomweb,
}

impl DeliveryTarget {
    pub const ALL: [DeliveryTarget; 2] = [DeliveryTarget::Webhook, DeliveryTarget::Dicomweb];

    pub fn as_str(self) -> &'static str {
        match self {
            DeliveryTarget::Webhook => "webhook",
            DeliveryTarget::Dicomweb => "dicomweb",
        }
    }

    pub fn parse(s: &str) -> Option<DeliveryTarget> {
        DeliveryTarget::ALL.into_iter().find(|k| k.as_str() == s)
    }
}

/// Where a delivery is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeliveryState {
    /// Owed: waiting for its due time, or being attempted.
    Pending,
    /// The receiver answered 2xx.
    Delivered,
    /// Every attempt failed (or it cannot be made at all); `error` says why.
    Failed,
}

impl DeliveryState {
    pub const ALL: [DeliveryState; 3] = [
        DeliveryState::Pending,
        DeliveryState::Delivered,
        DeliveryState::Failed,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            DeliveryState::Pending => "pending",
            DeliveryState::Delivered => "delivered",
            DeliveryState::Failed => "failed",
        }
    }

    pub fn parse(s: &str) -> Option<DeliveryState> {
        DeliveryState::ALL.into_iter().find(|k| k.as_str() == s)
    }
}

/// A delivery to enqueue.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NewDelivery {
    /// Also the `webhook-id` of every attempt.
    pub id: Uuid,
    pub target: DeliveryTarget,
    /// The DICOM export (`rtstruct`, `seg`) of a DICOMweb delivery; None for a webhook.
    pub format: Option<String>,
    /// The webhook's URL, or the DICOMweb root.
    pub url: String,
    /// What is sent: the webhook's body; `{}` for a DICOMweb delivery (the export is made
    /// from the job's result when it is attempted).
    pub payload: String,
}

/// A delivery as stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeliveryRecord {
    pub id: Uuid,
    /// Insertion order.
    pub seq: i64,
    /// The job that owes it.
    pub job_id: Uuid,
    pub target: DeliveryTarget,
    pub format: Option<String>,
    pub url: String,
    pub payload: String,
    pub state: DeliveryState,
    pub created_at: DateTime<Utc>,
    /// When it may be attempted (next); the last due time once settled.
    pub due_at: DateTime<Utc>,
    /// Attempts claimed so far (the one under way included).
    pub attempts: u32,
    /// The instance attempting it (while claimed).
    pub owner: Option<Uuid>,
    pub lease_until: Option<DateTime<Utc>>,
    pub delivered_at: Option<DateTime<Utc>>,
    /// What a DICOMweb store stored: the instance's SOP Instance UID, as the PACS listed it.
    pub sop_instance_uid: Option<String>,
    /// When it became delivered or failed: what retention counts from.
    pub settled_at: Option<DateTime<Utc>>,
    /// What the receiver answered to the last failed attempt (status and a bit of body),
    /// or why the delivery could not be made.
    pub error: Option<String>,
}

/// The outbox: each transition one statement guarded by the state and the owner it moves
/// from, as the job queue's.
pub trait Outbox: Send + Sync + 'static {
    /// Enqueues deliveries of job `job`, due at `now`, outside a job's finish (a queued
    /// job cancelled: the cancel and this are two commits).
    fn enqueue_deliveries(
        &self,
        job: Uuid,
        deliveries: &[NewDelivery],
        now: DateTime<Utc>,
    ) -> StoreResult<()>;
    /// Atomically claims the oldest due pending delivery (due at or before `now`, not
    /// under another live lease) for `lease`, counting one more attempt.
    fn claim_delivery(
        &self,
        lease: Lease,
        now: DateTime<Utc>,
    ) -> StoreResult<Option<DeliveryRecord>>;
    /// Records a failed attempt by `owner`: `error`, and the next due time, or (None) the
    /// delivery fails for good. False when `owner` no longer holds it.
    fn record_attempt(
        &self,
        id: Uuid,
        owner: Uuid,
        error: &str,
        next_due: Option<DateTime<Utc>>,
        now: DateTime<Utc>,
    ) -> StoreResult<bool>;
    /// Pending -> delivered, if `owner` holds it.
    /// Marks a claimed delivery delivered; `sop_instance_uid`: what a DICOMweb store stored.
    fn mark_delivered(
        &self,
        id: Uuid,
        owner: Uuid,
        sop_instance_uid: Option<&str>,
        now: DateTime<Utc>,
    ) -> StoreResult<bool>;
    /// The deliveries job `job` owes or owed, in the order they were enqueued.
    fn job_deliveries(&self, job: Uuid) -> StoreResult<Vec<DeliveryRecord>>;
    /// Retention: deletes the deliveries settled (delivered or failed) before `cutoff`;
    /// pending ones are never deleted.
    fn delete_settled_deliveries(&self, cutoff: DateTime<Utc>) -> StoreResult<usize>;
}
