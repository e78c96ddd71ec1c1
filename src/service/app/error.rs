//! The one error type of the application layer. It says what went wrong in the terms of
//! jobs and sessions; the HTTP layer alone turns it into a status code and problem+json.

use std::time::Duration;

use crate::imaging::ImagingError;
use crate::model::problem::ValidationError;
use crate::service::store::StoreError;

#[derive(Debug, thiserror::Error)]
pub enum AppError {
    /// Well-formed but invalid: every bad field named.
    #[error("{0}")]
    Validation(#[from] ValidationError),
    #[error("{what} {id:?} not found")]
    NotFound { what: &'static str, id: String },
    /// The resource is not in a state that allows the request.
    #[error("{0}")]
    Conflict(String),
    /// An idempotency key reused with another request body.
    #[error("Idempotency-Key {0:?} was used before with another request body")]
    IdempotencyMismatch(String),
    #[error("the job queue is full ({capacity} jobs waiting); retry later")]
    QueueFull {
        capacity: usize,
        retry_after: Duration,
    },
    /// Shutting down, abandoned, or a dependency does not answer: retry later.
    #[error("{0}")]
    Unavailable(String),
    /// An image import or export refused: the kind says whether the options, the file's
    /// format, its content or its size is at fault.
    #[error("{0}")]
    Imaging(#[from] ImagingError),
    /// Valid, but estimated to need more than the server allows (`--max-job-memory`): the
    /// field to change is named, with the estimate and the limit.
    #[error("the work is over the server's limit: {0}")]
    WorkLimit(ValidationError),
    /// A system the service calls for the request (the PACS) does not answer or answers an
    /// error: what it said, in a line.
    #[error("{0}")]
    Upstream(String),
    /// The service's own fault (a store failure, a panic, corrupt data).
    #[error("{0}")]
    Internal(String),
}

/// A store that fails is the service's fault.
impl From<StoreError> for AppError {
    fn from(e: StoreError) -> Self {
        AppError::Internal(e.to_string())
    }
}

impl AppError {
    pub fn not_found(what: &'static str, id: impl Into<String>) -> Self {
        AppError::NotFound {
            what,
            id: id.into(),
        }
    }
    pub fn internal(e: impl std::fmt::Display) -> Self {
        AppError::Internal(e.to_string())
    }
}

pub type AppResult<T> = Result<T, AppError>;
