//! The service: plan jobs on a worker pool, step-by-step feedback sessions, the forward
//! model and the scenarios over HTTP, with every accepted job persisted.
//!
//! Three layers, each calling only the one below it:
//! - [`http`]: routes, extractors, views, SSE and problem+json; thin
//! - [`app`]: the job queue, its runner and background tasks, sessions, the CPU budget;
//!   plain Rust with its own error, no HTTP in it
//! - [`store`]: the [`store::Store`] trait, typed records, migrations; SQLite embedded, or
//!   PostgreSQL shared by N instances (`--database-url`)
//!
//! beside [`config`] (flags and environment, resolved into [`Config`]), [`delivery`] (the
//! outbox's deliverer: signed webhooks, DICOMweb), [`metrics`] (the counters behind
//! `GET /metrics`) and [`shutdown`] (the one token every long-lived task stops on). Tests start the service on a listener of their own with [`serve`].

pub mod app;
pub mod config;
pub mod delivery;
pub mod http;
pub mod keys;
pub mod metrics;
pub mod shutdown;
pub mod store;

use std::future::Future;
use std::process::ExitCode;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use tokio::net::TcpListener;

use app::{App, JobsConfig};
pub use config::{Config, PlannerPriority, PlannerSched, ServeArgs};
pub use shutdown::Shutdown;
use store::{PostgresStore, SqliteStore, Store, StoreError};

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("{0}")]
    Config(String),
    #[error("server: {0}")]
    Io(#[from] std::io::Error),
}

pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Puts the calling planner thread behind the HTTP threads: planner threads (the workers
/// and rayon's pool) call it at start, so that with every core planning a status read still
/// runs the moment it arrives instead of waiting for a planner's time slice.
///
/// Under [`PlannerSched::Idle`] the thread moves to `SCHED_IDLE`: the scheduler runs it only
/// when no normal thread wants the core, and a normal thread that wakes preempts it at once
/// (a nice value only shrinks its share, and the waking thread may still wait up to a slice
/// of the planner's). Where that is refused the thread falls back to `nice`; under
/// [`PlannerSched::Normal`] it only adds `nice`. Linux only, where the policy and the nice
/// value are per thread; elsewhere it would slow the whole process, so it does nothing.
/// Neither needs a privilege; a failure is logged and ignored.
pub fn lower_priority(p: PlannerPriority) {
    #[cfg(target_os = "linux")]
    {
        if p.sched == PlannerSched::Idle {
            let param = libc::sched_param { sched_priority: 0 };
            // SAFETY: sched_setscheduler only reads `param`; pid 0 is the calling thread.
            if unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) } == 0 {
                return;
            }
            tracing::warn!(error = %std::io::Error::last_os_error(), nice = p.nice, "SCHED_IDLE refused for a planner thread; it runs nicer instead");
        }
        if p.nice > 0 {
            // SAFETY: setpriority only reads its arguments; who = 0 is the calling thread.
            let r = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, p.nice) };
            if r != 0 {
                tracing::warn!(nice = p.nice, error = %std::io::Error::last_os_error(), "cannot lower the planner thread's priority");
            }
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = p;
}

/// Connections a PostgreSQL store keeps beside one per worker: HTTP handlers, the lease
/// keeper, the live-state poller.
const POOL_EXTRA: usize = 16;

/// Opens the store (`cfg.database_url`, else SQLite in `cfg.data_dir`), starts the workers
/// and serves HTTP on `listener` until `shutdown` resolves; then (the [`Shutdown`] token
/// cancelled) stops accepting, drains the open requests, interrupts running jobs (they go
/// back to the queue) and waits for the workers.
pub async fn serve(
    listener: TcpListener,
    cfg: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServiceError> {
    let dir = cfg.data_dir.clone();
    let url = cfg.database_url.clone();
    let pool = u32::try_from(cfg.workers.saturating_add(POOL_EXTRA)).unwrap_or(u32::MAX);
    let store: Arc<dyn Store> = tokio::task::spawn_blocking(move || match url {
        Some(url) => Ok(Arc::new(PostgresStore::connect(&url, pool)?) as Arc<dyn Store>),
        None => Ok(Arc::new(SqliteStore::open(&dir)?) as Arc<dyn Store>),
    })
    .await
    .map_err(|e| ServiceError::Config(e.to_string()))?
    .map_err(ServiceError::Store)?;
    serve_with_store(listener, cfg, store, shutdown).await
}

/// [`serve`] with a store of the caller's choosing.
pub async fn serve_with_store(
    listener: TcpListener,
    cfg: Config,
    store: Arc<dyn Store>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServiceError> {
    let stop = Shutdown::new();
    let jobs = JobsConfig {
        workers: cfg.workers,
        capacity: cfg.queue_capacity,
        progress_flush: cfg.progress_flush,
        lease: cfg.lease,
        planner: cfg.planner,
        limits: cfg.limits,
    };
    let policy = Arc::new(delivery::Policy::new(
        cfg.delivery.clone(),
        cfg.dicomweb_url.clone(),
    ));
    let pacs = match &cfg.dicomweb_url {
        Some(url) => Some(delivery::dicomweb::Pacs::new(url).map_err(ServiceError::Config)?),
        None => None,
    };
    let app = Arc::new(
        App::start(store.clone(), jobs, policy.clone(), stop.clone())
            .await?
            .with_pacs(pacs),
    );
    delivery::Deliverer::start(
        &policy,
        store,
        app.clone(),
        app.metrics.clone(),
        cfg.lease,
        stop.clone(),
    )
    .map_err(|e| {
        stop.cancel();
        ServiceError::Config(e)
    })?;
    let state = http::ApiState::new(Arc::new(cfg), app.clone(), stop.clone());
    let router = http::app(state).map_err(ServiceError::Config)?;
    tracing::info!(addr = %listener.local_addr()?, workers = app.workers(), instance = %app.instance(), store = app.backend().as_str(), "serving");
    // The caller's signal cancels the token; everything else waits on the token.
    tokio::spawn({
        let stop = stop.clone();
        async move {
            tokio::select! {
                _ = shutdown => {
                    tracing::info!("shutting down: draining requests, interrupting running jobs");
                    stop.cancel();
                }
                _ = stop.cancelled() => {}
            }
        }
    });
    // With the peer address: rate limits and the audit log know the client's IP.
    let served = axum::serve(
        listener,
        axum::ServiceExt::<axum::extract::Request>::into_make_service_with_connect_info::<
            std::net::SocketAddr,
        >(router),
    )
    .with_graceful_shutdown(stop.clone().cancelled_owned())
    .await;
    // Also when the server failed: the workers stop either way.
    stop.cancel();
    app.join(Duration::from_secs(10)).await;
    tracing::info!("stopped");
    served.map_err(ServiceError::Io)
}

/// Resolves on SIGTERM or Ctrl-C.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

/// `ablation-planner serve`: runs the service until SIGTERM / Ctrl-C. Prints
/// `listening on ADDR` on stdout once the socket is bound.
pub fn run(args: ServeArgs) -> ExitCode {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        // Plain text when the log goes to a file or a collector (N instances under compose).
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
    let cfg = match Config::try_from(&args) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("invalid configuration: {e}");
            return ExitCode::from(2);
        }
    };
    // rayon's pool does the planners' heavy lifting: its threads run nicer than tokio's.
    let planner = cfg.planner;
    if let Err(e) = rayon::ThreadPoolBuilder::new()
        .start_handler(move |_| lower_priority(planner))
        .build_global()
    {
        tracing::warn!(error = %e, "rayon's pool was already set up; its priority is unchanged");
    }
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(cfg.http_threads)
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: cannot start the runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    rt.block_on(async move {
        let listener = match TcpListener::bind(&args.bind).await {
            Ok(l) => l,
            Err(e) => {
                eprintln!("error: cannot listen on {}: {e}", args.bind);
                return ExitCode::FAILURE;
            }
        };
        match listener.local_addr() {
            Ok(a) => {
                use std::io::Write;
                println!("listening on {a}");
                let _ = std::io::stdout().flush();
            }
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        }
        match serve(listener, cfg, shutdown_signal()).await {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::FAILURE
            }
        }
    })
}
