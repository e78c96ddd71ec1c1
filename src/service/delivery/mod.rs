//! Deliveries to other systems: a job's `callback` (a signed webhook, [`webhook`]) and its
//! `deliver.dicomweb` (its DICOM exports stored on the PACS, [`dicomweb`]).
//!
//! - [`Policy`] is what the application asks ([`Outbound`]): whether a submitted job's
//!   deliveries can be made here (the allow-list, the PACS), and what a finished job owes,
//!   which the worker hands to the store in the finish's own transaction (the outbox,
//!   [`crate::service::store::outbox`]).
//! - [`Deliverer`] is a tokio task that claims due rows under a lease (any instance may
//!   deliver any row) and attempts them, a few at once, never on a planner's thread. A 2xx
//!   delivers; anything else is retried after 1 s, 2 s, 4 s ... (capped), and after the
//!   last attempt the row is `failed` with what the receiver answered. It wakes on a
//!   delivery enqueued here, on PostgreSQL on one enqueued by any instance (`NOTIFY`),
//!   and polls every [`POLL`] as the safety net; it stops at the [`Shutdown`].
//!
//! Redirects are not followed: a 3xx is a failed attempt, so that a receiver cannot send
//! the service past the allow-list.

pub mod config;
pub mod dicomweb;
pub mod webhook;

use std::sync::Arc;
use std::time::Duration;

use chrono::Utc;
use tokio::sync::{Notify, Semaphore};
use uuid::Uuid;

pub use config::{DeliveryArgs, DeliveryConfig, Prefix, Secret};

use crate::control::deliver::DicomFormat;
use crate::control::PlanJob;
use crate::imaging::ExportFormat;
use crate::model::problem::{from_value, FieldError, ValidationError};
use crate::service::app::{App, AppError, Outbound};
use crate::service::metrics::Metrics;
use crate::service::shutdown::Shutdown;
use crate::service::store::{
    DeliveryRecord, DeliveryTarget, Finish, JobRecord, JobState, Lease, NewDelivery, QueueEvent,
    Store,
};

/// How often the deliverer looks for due rows without a wake-up.
pub const POLL: Duration = Duration::from_secs(1);
/// Attempts under way at once on one instance.
const CONCURRENT: usize = 8;
/// The longest one attempt may take (the lease is longer).
const MAX_ATTEMPT_TIME: Duration = Duration::from_secs(60);

/// An error with its causes (a refused connection says why only in its source).
pub(crate) fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cause = c.source();
    }
    s
}

/// The service's [`Outbound`]: the configuration, and the deliverer's doorbell.
pub struct Policy {
    cfg: DeliveryConfig,
    /// The PACS's DICOMweb root (`--dicomweb-url`); None: `deliver.dicomweb` is refused.
    dicomweb_url: Option<String>,
    bell: Arc<Notify>,
}

impl Policy {
    pub fn new(cfg: DeliveryConfig, dicomweb_url: Option<String>) -> Policy {
        Policy {
            cfg,
            dicomweb_url,
            bell: Arc::new(Notify::new()),
        }
    }

    /// Why `url` cannot be a callback here, if it cannot.
    fn refuse_callback(&self, url: &str) -> Option<String> {
        if self.cfg.webhook_allow.is_empty() {
            return Some(
                "this server accepts no callbacks: it has no --webhook-allow prefix configured"
                    .into(),
            );
        }
        let u = match config::web_url(url) {
            Ok(u) => u,
            Err(e) => return Some(e),
        };
        if self.cfg.webhook_allow.iter().any(|p| p.admits(&u)) {
            return None;
        }
        let allowed: Vec<String> = self
            .cfg
            .webhook_allow
            .iter()
            .map(|p| p.to_string())
            .collect();
        Some(format!(
            "{url:?} is not under an allowed prefix ({})",
            allowed.join(", ")
        ))
    }

    /// Why `job`'s `deliver.dicomweb` cannot be made here, if it cannot.
    fn refuse_dicomweb(&self, job: &PlanJob, formats: &[DicomFormat]) -> Option<String> {
        if formats.is_empty() {
            return Some("name at least one export: rtstruct or seg".into());
        }
        if self.dicomweb_url.is_none() {
            return Some(
                "this server has no PACS to store in: start it with --dicomweb-url".into(),
            );
        }
        match &job.problem {
            None => Some(
                "the DICOM exports need a problem imported from images: this job is planned on a scenario"
                    .into(),
            ),
            Some(spec) => crate::imaging::dicom_refusal(spec).map(str::to_string),
        }
    }
}

impl Outbound for Policy {
    fn admit(&self, job: &PlanJob) -> Result<(), ValidationError> {
        let mut errors = Vec::new();
        if let Some(why) = job
            .callback
            .as_ref()
            .and_then(|c| self.refuse_callback(&c.url))
        {
            errors.push(FieldError {
                field: "callback.url".into(),
                message: why,
            });
        }
        if let Some(why) = job
            .deliver
            .as_ref()
            .and_then(|d| self.refuse_dicomweb(job, &d.dicomweb))
        {
            errors.push(FieldError {
                field: "deliver.dicomweb".into(),
                message: why,
            });
        }
        if errors.is_empty() {
            Ok(())
        } else {
            Err(ValidationError { errors })
        }
    }

    fn owed(&self, rec: &JobRecord, finish: &Finish) -> Vec<NewDelivery> {
        let job: PlanJob = match from_value(rec.body.clone()) {
            Ok(j) => j,
            Err(_) => return Vec::new(),
        };
        let mut out = Vec::new();
        if let Some(cb) = &job.callback {
            out.push(NewDelivery {
                id: Uuid::new_v4(),
                target: DeliveryTarget::Webhook,
                format: None,
                url: cb.url.clone(),
                payload: webhook::body(rec, finish),
            });
        }
        if finish.state == JobState::Succeeded {
            let mut formats: Vec<DicomFormat> = Vec::new();
            for f in job.deliver.map(|d| d.dicomweb).unwrap_or_default() {
                // Each export once, in the order first named.
                if !formats.contains(&f) {
                    formats.push(f);
                }
            }
            for f in formats {
                out.push(NewDelivery {
                    id: Uuid::new_v4(),
                    target: DeliveryTarget::Dicomweb,
                    format: Some(f.as_str().into()),
                    // Empty when the server lost its PACS since the submission: the
                    // delivery then fails saying so.
                    url: self.dicomweb_url.clone().unwrap_or_default(),
                    payload: "{}".into(),
                });
            }
        }
        out
    }

    fn wake(&self) {
        self.bell.notify_one();
    }
}

/// Why an attempt failed, and whether another could succeed.
struct Failure {
    message: String,
    retry: bool,
}

impl Failure {
    fn retry(message: impl Into<String>) -> Failure {
        Failure {
            message: message.into(),
            retry: true,
        }
    }
    fn fatal(message: impl Into<String>) -> Failure {
        Failure {
            message: message.into(),
            retry: false,
        }
    }
}

/// The task that sends the outbox's rows.
pub struct Deliverer {
    store: Arc<dyn Store>,
    /// The application, for the exports a DICOMweb delivery stores.
    app: Arc<App>,
    metrics: Arc<Metrics>,
    client: reqwest::Client,
    cfg: DeliveryConfig,
    bell: Arc<Notify>,
    /// This instance: the owner of the rows it claims.
    owner: Uuid,
    /// How long a claim lasts; an attempt that outlives it may be made again elsewhere.
    lease: Duration,
    /// The longest one attempt may take.
    timeout: Duration,
}

impl Deliverer {
    /// Starts delivering for `policy`'s configuration until `shutdown`; `lease` is how
    /// long a claimed row stays this instance's (attempts time out well within it).
    pub fn start(
        policy: &Policy,
        store: Arc<dyn Store>,
        app: Arc<App>,
        metrics: Arc<Metrics>,
        lease: Duration,
        shutdown: Shutdown,
    ) -> Result<tokio::task::JoinHandle<()>, String> {
        let timeout = (lease * 2 / 3).clamp(Duration::from_secs(5), MAX_ATTEMPT_TIME);
        let client = reqwest::Client::builder()
            .redirect(reqwest::redirect::Policy::none())
            .user_agent(concat!("ablation-planner/", env!("CARGO_PKG_VERSION")))
            .connect_timeout(timeout.min(Duration::from_secs(10)))
            .timeout(timeout)
            .build()
            .map_err(|e| format!("the delivery client: {}", chain(&e)))?;
        let owner = app.instance();
        let me = Arc::new(Deliverer {
            store,
            app,
            metrics,
            client,
            cfg: policy.cfg.clone(),
            bell: policy.bell.clone(),
            owner,
            lease: lease.max(timeout + Duration::from_secs(5)),
            timeout,
        });
        Ok(tokio::spawn(me.run(shutdown)))
    }

    async fn run(self: Arc<Self>, shutdown: Shutdown) {
        // Deliveries other instances enqueue (a shared store) ring the same bell.
        let (store, bell) = (self.store.clone(), self.bell.clone());
        let subscribed = tokio::task::spawn_blocking(move || {
            store.subscribe(Box::new(move |ev| {
                if matches!(ev, QueueEvent::Delivery | QueueEvent::Resync) {
                    bell.notify_one();
                }
            }))
        })
        .await;
        if let Ok(Err(e)) = subscribed {
            tracing::warn!(error = %e, "no delivery wake-ups from the store; polling only");
        }
        let slots = Arc::new(Semaphore::new(CONCURRENT));
        loop {
            let slot = tokio::select! {
                s = slots.clone().acquire_owned() => match s {
                    Ok(s) => s,
                    Err(_) => break,
                },
                _ = shutdown.cancelled() => break,
            };
            let me = self.clone();
            let lease = Lease {
                owner: self.owner,
                until: Utc::now() + self.lease,
            };
            let claimed =
                tokio::task::spawn_blocking(move || me.store.claim_delivery(lease, Utc::now()))
                    .await;
            match claimed {
                Ok(Ok(Some(d))) => {
                    let me = self.clone();
                    tokio::spawn(async move {
                        me.attempt(d).await;
                        drop(slot);
                    });
                    continue;
                }
                Ok(Ok(None)) => {}
                Ok(Err(e)) => tracing::warn!(error = %e, "claiming a delivery failed"),
                Err(e) => tracing::warn!(error = %e, "claiming a delivery failed"),
            }
            drop(slot);
            tokio::select! {
                _ = self.bell.notified() => {}
                _ = tokio::time::sleep(POLL) => {}
                _ = shutdown.cancelled() => break,
            }
        }
    }

    /// One attempt of a claimed row, and its outcome recorded.
    async fn attempt(self: Arc<Self>, d: DeliveryRecord) {
        let outcome = if d.attempts > self.cfg.attempts {
            // Claimed again after attempts cut short (the instance died during them).
            Err(Failure::fatal(format!(
                "gave up after {} attempts; the last: {}",
                self.cfg.attempts,
                d.error.as_deref().unwrap_or("cut short")
            )))
        } else {
            match d.target {
                DeliveryTarget::Webhook => self.webhook(&d).await,
                DeliveryTarget::Dicomweb => self.dicomweb(&d).await,
            }
        };
        let target = d.target.as_str();
        let me = self.clone();
        let recorded = tokio::task::spawn_blocking(move || {
            let now = Utc::now();
            match outcome {
                Ok(uid) => me
                    .store
                    .mark_delivered(d.id, me.owner, uid.as_deref(), now)
                    .map(|held| (held, "delivered", None)),
                Err(f) => {
                    let next = (f.retry && d.attempts < me.cfg.attempts)
                        .then(|| chrono::Duration::from_std(me.cfg.backoff(d.attempts)).ok())
                        .flatten()
                        .map(|wait| now + wait);
                    let outcome = if next.is_some() { "retried" } else { "failed" };
                    me.store
                        .record_attempt(d.id, me.owner, &f.message, next, now)
                        .map(|held| (held, outcome, Some(f.message)))
                }
            }
            .map(|(held, outcome, error)| (held, outcome, error, d))
        })
        .await;
        match recorded {
            Ok(Ok((held, outcome, error, d))) => {
                self.metrics.record_delivery(target, outcome);
                if !held {
                    tracing::warn!(delivery = %d.id, "the delivery's lease ran out during its attempt; another may repeat it");
                }
                match error {
                    None => {
                        tracing::info!(delivery = %d.id, job = %d.job_id, kind = target, attempts = d.attempts, "delivered")
                    }
                    Some(e) => {
                        tracing::warn!(delivery = %d.id, job = %d.job_id, kind = target, attempts = d.attempts, outcome, error = %e, "delivery attempt failed")
                    }
                }
            }
            Ok(Err(e)) => tracing::error!(error = %e, "recording a delivery attempt failed"),
            Err(e) => tracing::error!(error = %e, "recording a delivery attempt failed"),
        }
    }

    async fn webhook(&self, d: &DeliveryRecord) -> Result<Option<String>, Failure> {
        let secret = self.cfg.secret.as_ref().ok_or_else(|| {
            Failure::fatal("this server has no --webhook-secret-file to sign webhooks with")
        })?;
        webhook::post(
            &self.client,
            secret,
            &d.id.to_string(),
            &d.url,
            &d.payload,
            Utc::now(),
            self.timeout,
        )
        .await
        .map(|_| None)
        .map_err(Failure::retry)
    }

    /// Stores the export; the SOP Instance UID the PACS stored.
    async fn dicomweb(&self, d: &DeliveryRecord) -> Result<Option<String>, Failure> {
        if d.url.is_empty() {
            return Err(Failure::fatal(
                "this server has no --dicomweb-url to store the export in",
            ));
        }
        let format = match d.format.as_deref().and_then(DicomFormat::parse) {
            Some(DicomFormat::Rtstruct) => ExportFormat::Rtstruct,
            Some(DicomFormat::Seg) => ExportFormat::Seg,
            None => {
                return Err(Failure::fatal(format!(
                    "unknown DICOM export {:?}",
                    d.format
                )))
            }
        };
        let bytes = self
            .app
            .export(d.job_id, format, None)
            .await
            .map_err(|e| match e {
                // The job is gone (retention) or cannot be exported: no retry helps.
                AppError::NotFound { .. } | AppError::Conflict(_) | AppError::Imaging(_) => {
                    Failure::fatal(format!("the export cannot be made: {e}"))
                }
                e => Failure::retry(format!("the export failed: {e}")),
            })?;
        dicomweb::stow(&self.client, &d.url, vec![bytes])
            .await
            .map(|o| o.stored.into_iter().next().map(|s| s.sop_instance_uid))
            .map_err(|e| Failure::retry(e.to_string()))
    }
}
