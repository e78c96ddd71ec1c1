//! The HTTP service (issue #4): routes, jobs and worker pool, sessions, store, errors, config.
//! A thin layer over `control` and `planner`.

pub mod config;

pub use config::ServeArgs;

/// Runs the service until SIGTERM / Ctrl-C. Returns the process exit code.
pub fn run(_args: ServeArgs) -> std::process::ExitCode {
    eprintln!("the HTTP service is not built yet");
    std::process::ExitCode::FAILURE
}
