//! The one shutdown signal of the service: a [`Shutdown`] token, cloned into every
//! long-lived task and thread (the HTTP server, the SSE streams, the session steps, the
//! rate limiter's sweep, and the job side's tasks and planner threads), as tokio's
//! mini-redis hands its shutdown broadcast around.
//!
//! SIGTERM (or Ctrl-C, or the future a test passes to [`super::serve`]) cancels it once;
//! then the server stops accepting and drains the open requests, the runner interrupts the
//! running jobs and hands them back to the queue, every task of the job side ends, and
//! `serve` waits for them ([`super::app::App::join`]) and returns. Tasks await
//! [`Shutdown::cancelled`]; planner threads, which never wait on it, read
//! [`Shutdown::is_cancelled`] between jobs and are woken by the runner.

use tokio_util::sync::{CancellationToken, WaitForCancellationFutureOwned};

/// A cancellation token: async tasks await it, planner threads read it.
#[derive(Clone, Default)]
pub struct Shutdown {
    token: CancellationToken,
}

impl Shutdown {
    pub fn new() -> Shutdown {
        Shutdown::default()
    }

    /// Begins the shutdown (idempotent).
    pub fn cancel(&self) {
        self.token.cancel();
    }

    pub fn is_cancelled(&self) -> bool {
        self.token.is_cancelled()
    }

    /// Resolves once the shutdown has begun.
    pub async fn cancelled(&self) {
        self.token.cancelled().await
    }

    /// [`Shutdown::cancelled`] as an owned future (for `with_graceful_shutdown`).
    pub fn cancelled_owned(self) -> WaitForCancellationFutureOwned {
        self.token.cancelled_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn one_cancel_reaches_tasks_and_threads() {
        let s = Shutdown::new();
        assert!(!s.is_cancelled());
        let task = tokio::spawn(s.clone().cancelled_owned());
        s.cancel();
        s.cancel();
        task.await.unwrap();
        let thread = {
            let s = s.clone();
            std::thread::spawn(move || s.is_cancelled())
        };
        assert!(thread.join().unwrap());
        s.cancelled().await;
    }
}
