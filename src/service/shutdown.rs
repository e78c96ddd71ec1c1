//! The one shutdown signal of the service: a [`Shutdown`] token, cloned into every
//! long-lived task and thread (the HTTP server, the SSE streams, the session steps, the
//! rate limiter's sweep, the workers and their helpers), as tokio's mini-redis hands its
//! shutdown broadcast around.
//!
//! SIGTERM (or Ctrl-C, or the future a test passes to [`super::serve`]) cancels it once;
//! then the server stops accepting and drains the open requests, the running jobs are
//! interrupted and handed back to the queue, and `serve` waits for the workers and returns.

use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use tokio_util::sync::{CancellationToken, WaitForCancellationFutureOwned};

use super::lock;

/// A cancellation token that async tasks await and planner threads (plain std threads)
/// can block on with a timeout.
#[derive(Clone, Default)]
pub struct Shutdown {
    token: CancellationToken,
    /// For the std threads: set with the token, waited on with a timeout.
    threads: Arc<(Mutex<bool>, Condvar)>,
}

impl Shutdown {
    pub fn new() -> Shutdown {
        Shutdown::default()
    }

    /// Begins the shutdown (idempotent).
    pub fn cancel(&self) {
        let (m, cv) = &*self.threads;
        *lock(m) = true;
        cv.notify_all();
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

    /// Blocks the calling (non-async) thread for up to `timeout`; whether the shutdown
    /// has begun.
    pub fn wait_timeout(&self, timeout: Duration) -> bool {
        let (m, cv) = &*self.threads;
        let g = lock(m);
        let (g, _) = cv
            .wait_timeout_while(g, timeout, |cancelled| !*cancelled)
            .unwrap_or_else(|e| e.into_inner());
        *g
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn one_cancel_reaches_tasks_and_threads() {
        let s = Shutdown::new();
        assert!(!s.is_cancelled());
        assert!(!s.wait_timeout(Duration::from_millis(1)));
        let thread = {
            let s = s.clone();
            std::thread::spawn(move || s.wait_timeout(Duration::from_secs(600)))
        };
        let task = tokio::spawn(s.clone().cancelled_owned());
        s.cancel();
        s.cancel();
        task.await.unwrap();
        assert!(thread.join().unwrap());
        assert!(s.is_cancelled());
        s.cancelled().await;
    }
}
