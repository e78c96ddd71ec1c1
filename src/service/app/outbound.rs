//! What a job owes other systems when it ends, as the application sees it: a hook the
//! service installs ([`crate::service::delivery`] implements it), so that the application
//! neither knows URLs and signatures nor sends anything itself. Submission asks it whether
//! a job's `callback` and `deliver` can be honoured here; a worker asks it what a finished
//! job owes and hands that to the store in the finish's own transaction; the deliverer,
//! woken by it, sends the rows on.

use std::sync::Arc;

use uuid::Uuid;

use super::queue::Queue;
use super::{blocking, AppResult};
use crate::control::PlanJob;
use crate::model::problem::ValidationError;
use crate::service::store::{DeliveryRecord, Finish, JobRecord};

/// The service's side of deliveries.
pub trait Outbound: Send + Sync + 'static {
    /// Whether this server can deliver what `job` asks (its allow-list, its PACS); the
    /// error names the field (`callback.url`, `deliver.dicomweb`).
    fn admit(&self, job: &PlanJob) -> Result<(), ValidationError>;
    /// The deliveries a job ending with `finish` owes (`rec`: the job as claimed).
    fn owed(&self, rec: &JobRecord, finish: &Finish) -> Vec<crate::service::store::NewDelivery>;
    /// Deliveries were enqueued here: the deliverer looks at once instead of at its next
    /// poll. Returns at once.
    fn wake(&self);
}

impl Queue {
    /// The deliveries job `id` owes or owed, in the order they were enqueued.
    pub async fn deliveries(self: &Arc<Self>, id: Uuid) -> AppResult<Vec<DeliveryRecord>> {
        let me = self.clone();
        blocking(move || Ok(me.store.job_deliveries(id)?)).await
    }

    /// Enqueues what a job cancelled while queued owes (its end is already committed: a
    /// crash between the two loses these, the only ones not written with the end).
    pub(super) fn owe_after_cancel(&self, rec: &JobRecord) {
        let finish = Finish {
            state: rec.state,
            result: None,
            error: rec.error.clone(),
            progress: rec.progress,
            finished_at: rec.finished_at.unwrap_or_else(chrono::Utc::now),
            deliveries: Vec::new(),
        };
        let owed = self.outbound.owed(rec, &finish);
        if owed.is_empty() {
            return;
        }
        match self
            .store
            .enqueue_deliveries(rec.id, &owed, finish.finished_at)
        {
            Ok(()) => self.outbound.wake(),
            Err(e) => {
                tracing::error!(job = %rec.id, error = %e, "enqueueing a cancelled job's deliveries failed")
            }
        }
    }
}

/// An application that delivers nothing (an embedding without the service's deliverer, and
/// the tests of the job core): a job that asks for a delivery is refused naming the field.
pub struct NoDeliveries;

impl Outbound for NoDeliveries {
    fn admit(&self, job: &PlanJob) -> Result<(), ValidationError> {
        if job.callback.is_some() {
            return Err(ValidationError::one(
                "callback",
                "this program delivers nothing: submit the job to the service (POST /v1/jobs)",
            ));
        }
        if job.deliver.is_some() {
            return Err(ValidationError::one(
                "deliver",
                "this program delivers nothing: submit the job to the service (POST /v1/jobs)",
            ));
        }
        Ok(())
    }

    fn owed(&self, _: &JobRecord, _: &Finish) -> Vec<crate::service::store::NewDelivery> {
        Vec::new()
    }

    fn wake(&self) {}
}
