//! Service configuration: flags with environment fallbacks, resolved into a [`Config`].

use std::net::IpAddr;
use std::path::PathBuf;
use std::time::Duration;

use ipnet::IpNet;

use super::delivery::{DeliveryArgs, DeliveryConfig};
use super::keys::{read_keys_file, ApiKey, KeyRing};
pub use crate::service::app::Limits;

pub const DEFAULT_QUEUE_CAPACITY: usize = 1024;
/// 16 MiB (the flag's default is written `16MiB`).
pub const DEFAULT_BODY_LIMIT: usize = 16 << 20;
pub const DEFAULT_REQUEST_TIMEOUT_S: f64 = 30.0;
pub const DEFAULT_STEP_TIMEOUT_S: f64 = 300.0;
pub const DEFAULT_LEASE_S: f64 = 30.0;
/// Planner threads run this much nicer than the HTTP threads (Linux), under
/// `--planner-sched normal`.
pub const DEFAULT_PLANNER_NICE: i32 = 10;

/// How the planner threads (workers and rayon's pool) are scheduled beside the HTTP
/// threads (Linux; elsewhere both are ignored).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PlannerSched {
    /// `SCHED_IDLE`: a planner thread runs only on a core nothing else wants, and any
    /// other thread that wakes (an HTTP request) takes its core at once.
    Idle,
    /// The normal policy at `--planner-nice`: planners still get a share of a busy core.
    Normal,
}
pub const DEFAULT_MAX_JOB_S: f64 = 900.0;
pub const DEFAULT_MAX_STEP_S: f64 = 60.0;
/// 4 GiB (the flag's default is written `4GiB`).
pub const DEFAULT_MAX_JOB_MEMORY: usize = 4 << 30;
/// Seven days.
pub const DEFAULT_RETENTION_S: f64 = 604_800.0;

/// `ablation-planner serve` flags. Every flag has an environment fallback.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// Address to listen on (port 0 picks a free port; the bound address is printed).
    #[arg(long, env = "ABLATION_BIND", default_value = "127.0.0.1:8080")]
    pub bind: String,
    /// Directory of the embedded store (SQLite, `ablation.db`); created when missing.
    /// Unused with `--database-url`.
    #[arg(long, env = "ABLATION_DATA_DIR", default_value = "./data")]
    pub data_dir: PathBuf,
    /// A `postgres://` URL: the store is that PostgreSQL database, which any number of
    /// instances may share. Without it the embedded SQLite in `--data-dir`. TLS as libpq
    /// reads the URL: `?sslmode=require` (encrypted), `?sslmode=verify-full&sslrootcert=
    /// /path/ca.pem` (encrypted, the server's certificate checked against that authority
    /// and the host name); `prefer` by default.
    #[arg(long, env = "ABLATION_DATABASE_URL", hide_env_values = true)]
    pub database_url: Option<String>,
    /// Planner worker threads (default: the number of cores). 0 accepts and queues jobs
    /// without running them.
    #[arg(long, env = "ABLATION_WORKERS")]
    pub workers: Option<usize>,
    /// Threads of the async runtime that serves HTTP (default: the number of cores). The
    /// store calls and the session steps run on its blocking pool, the jobs on the workers.
    #[arg(long, env = "ABLATION_HTTP_THREADS")]
    pub http_threads: Option<usize>,
    /// Most jobs waiting in the queue; one more is answered 429.
    #[arg(long, env = "ABLATION_QUEUE_CAPACITY", default_value_t = DEFAULT_QUEUE_CAPACITY)]
    pub queue_capacity: usize,
    /// Largest request body: bytes, or with a unit (KiB, MiB, GiB, KB, MB, GB).
    #[arg(long, env = "ABLATION_BODY_LIMIT", default_value = "16MiB", value_parser = parse_size)]
    pub body_limit: usize,
    /// Require `Authorization: Bearer KEY` on every route except /healthz, /readyz,
    /// /openapi.yaml and the UI (its pages and files). The key is an admin key named `admin`.
    #[arg(long, env = "ABLATION_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// API keys with scopes, one a line `name:scope:sha256-hex-of-key` (scope read, submit
    /// or admin; `#` comments). With it (or `--api-key`) every /v1 route and /metrics
    /// needs a key.
    #[arg(long, env = "ABLATION_API_KEYS_FILE")]
    pub api_keys_file: Option<PathBuf>,
    /// Requests per second per API key (token bucket, burst N; callers without a key are
    /// counted per client IP); beyond it 429 with Retry-After. Off by default.
    #[arg(long, env = "ABLATION_RATE_LIMIT")]
    pub rate_limit: Option<u32>,
    /// A reverse proxy (an address or a CIDR network; repeat the flag or separate with
    /// commas) whose `X-Forwarded-For` names the client: the rate limit and the audit log
    /// then take the right-most address in it that is no trusted proxy. None by default:
    /// the header is ignored and the client is the socket's peer.
    #[arg(long, env = "ABLATION_TRUSTED_PROXY", value_delimiter = ',', value_parser = parse_net)]
    pub trusted_proxy: Vec<IpNet>,
    /// Origins allowed by CORS (comma-separated, or `*`); none by default (same origin).
    #[arg(long, env = "ABLATION_CORS_ORIGIN", value_delimiter = ',')]
    pub cors_origin: Vec<String>,
    /// Timeout of the synchronous routes (simulate, scenarios, job and session reads), s.
    #[arg(long, env = "ABLATION_REQUEST_TIMEOUT", default_value_t = DEFAULT_REQUEST_TIMEOUT_S)]
    pub request_timeout: f64,
    /// Timeout of a feedback-session step (the planner runs inside the request), s.
    #[arg(long, env = "ABLATION_STEP_TIMEOUT", default_value_t = DEFAULT_STEP_TIMEOUT_S)]
    pub step_timeout: f64,
    /// A directory whose files override the UI built into the binary (for working on the
    /// UI without a rebuild); none by default: the embedded UI is served.
    #[arg(long, env = "ABLATION_STATIC_DIR")]
    pub static_dir: Option<PathBuf>,
    /// How long a claim on a running job lasts unless renewed, s. The running instance
    /// renews it a few times per period; a job whose owner died runs again once it expires.
    #[arg(long, env = "ABLATION_LEASE_S", default_value_t = DEFAULT_LEASE_S)]
    pub lease_s: f64,
    /// Scheduling of the planner threads (workers and rayon's pool): `idle` (SCHED_IDLE,
    /// the default) yields a core to any other thread at once, so that status reads wait
    /// for no planner; `normal` runs them at `--planner-nice` (Linux; elsewhere ignored).
    #[arg(long, env = "ABLATION_PLANNER_SCHED", value_enum, default_value_t = PlannerSched::Idle)]
    pub planner_sched: PlannerSched,
    /// Nice value the planner threads add to their own, 0 to 19, under `--planner-sched
    /// normal` (and where SCHED_IDLE is refused), so that with every core planning the
    /// HTTP threads still get most of a core (Linux; elsewhere ignored).
    #[arg(long, env = "ABLATION_PLANNER_NICE", default_value_t = DEFAULT_PLANNER_NICE)]
    pub planner_nice: i32,
    /// Most wall-clock time a job's plan may take, s: a job stops at the smaller of this and
    /// its `deadline_s` with its best plan so far (`stop_reason: deadline`).
    #[arg(long, env = "ABLATION_MAX_JOB_S", default_value_t = DEFAULT_MAX_JOB_S)]
    pub max_job_s: f64,
    /// Most time one session step's re-plan may take, s: past it the step answers with the
    /// best cut found so far. Must be below `--step-timeout` (which abandons the step): a start
    /// with it at or above is refused.
    #[arg(long, env = "ABLATION_MAX_STEP_S", default_value_t = DEFAULT_MAX_STEP_S)]
    pub max_step_s: f64,
    /// Largest estimated peak memory of one job or session (bytes, or with a unit: 512MiB,
    /// 4GiB); bigger ones are refused 422 before they are queued.
    #[arg(long, env = "ABLATION_MAX_JOB_MEMORY", default_value = "4GiB", value_parser = parse_size)]
    pub max_job_memory: usize,
    /// How long finished jobs and ended or idle sessions are kept, s; a background sweep
    /// deletes older ones every min(retention / 2, 60 s).
    #[arg(long, env = "ABLATION_RETENTION_S", default_value_t = DEFAULT_RETENTION_S)]
    pub retention_s: f64,
    /// The DICOMweb root of the hospital's PACS (`https://pacs/dicom-web`): a job's
    /// `deliver.dicomweb` stores its exports there (STOW-RS), and imports fetch RT Structure
    /// Sets from it (WADO-RS). None by default: no PACS is reached.
    #[arg(long, env = "ABLATION_DICOMWEB_URL")]
    pub dicomweb_url: Option<String>,
    /// Webhooks: the signing secret, the allow-list, the attempts.
    #[command(flatten)]
    pub delivery: DeliveryArgs,
}

/// The resolved configuration of a running service.
#[derive(Debug, Clone)]
pub struct Config {
    pub data_dir: PathBuf,
    /// PostgreSQL shared by the instances; None: SQLite in `data_dir`.
    pub database_url: Option<String>,
    pub workers: usize,
    /// Worker threads of the async runtime (`serve` builds it; tests bring their own).
    pub http_threads: usize,
    pub queue_capacity: usize,
    pub body_limit: usize,
    pub api_key: Option<String>,
    /// The keys of `--api-keys-file` (`api_key` is added to them as `admin`).
    pub api_keys: Vec<ApiKey>,
    /// Requests per second per key or client IP; None: no limit.
    pub rate_limit: Option<u32>,
    /// Proxies whose `X-Forwarded-For` names the client (`--trusted-proxy`).
    pub trusted_proxies: Vec<IpNet>,
    pub cors_origins: Vec<String>,
    pub request_timeout: Duration,
    pub step_timeout: Duration,
    pub static_dir: Option<PathBuf>,
    /// How often a running job's progress is written to the store.
    pub progress_flush: Duration,
    /// How long a claim on a running job lasts unless renewed.
    pub lease: Duration,
    /// How the planner threads are scheduled.
    pub planner: PlannerPriority,
    /// Deadlines, work limits and retention.
    pub limits: Limits,
    /// The PACS's DICOMweb root (`--dicomweb-url`); None: no PACS.
    pub dicomweb_url: Option<String>,
    /// Webhooks (secret, allow-list) and the attempts of every delivery.
    pub delivery: DeliveryConfig,
}

/// The scheduling of the planner threads (see [`crate::service::lower_priority`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlannerPriority {
    pub sched: PlannerSched,
    /// Nice value under [`PlannerSched::Normal`] (0: as the HTTP threads), and the fallback
    /// where SCHED_IDLE is refused.
    pub nice: i32,
}

impl Default for PlannerPriority {
    fn default() -> Self {
        PlannerPriority {
            sched: PlannerSched::Idle,
            nice: DEFAULT_PLANNER_NICE,
        }
    }
}

/// The number of cores, the default worker count.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

impl Config {
    /// Defaults for a data directory (what `serve` uses without flags).
    pub fn new(data_dir: impl Into<PathBuf>) -> Config {
        Config {
            data_dir: data_dir.into(),
            database_url: None,
            workers: cores(),
            http_threads: cores(),
            queue_capacity: DEFAULT_QUEUE_CAPACITY,
            body_limit: DEFAULT_BODY_LIMIT,
            api_key: None,
            api_keys: Vec::new(),
            rate_limit: None,
            trusted_proxies: Vec::new(),
            cors_origins: Vec::new(),
            request_timeout: Duration::from_secs_f64(DEFAULT_REQUEST_TIMEOUT_S),
            step_timeout: Duration::from_secs_f64(DEFAULT_STEP_TIMEOUT_S),
            static_dir: None,
            progress_flush: Duration::from_secs(1),
            lease: Duration::from_secs_f64(DEFAULT_LEASE_S),
            planner: PlannerPriority::default(),
            limits: Limits::default(),
            dicomweb_url: None,
            delivery: DeliveryConfig::default(),
        }
    }
}

impl TryFrom<&ServeArgs> for Config {
    type Error = String;

    fn try_from(a: &ServeArgs) -> Result<Config, String> {
        let secs = |v: f64, flag: &str| {
            if v.is_finite() && v > 0.0 && v < 1e9 {
                Ok(Duration::from_secs_f64(v))
            } else {
                Err(format!(
                    "--{flag} must be a positive number of seconds, got {v}"
                ))
            }
        };
        if a.api_key.as_deref() == Some("") {
            return Err("--api-key must not be empty".into());
        }
        // The keeper renews a few times per lease; below a second a slow store write could
        // outlast one and a live run would be taken back.
        if a.lease_s < 1.0 {
            return Err(format!(
                "--lease-s must be at least 1 second, got {}",
                a.lease_s
            ));
        }
        if !(0..=19).contains(&a.planner_nice) {
            return Err(format!(
                "--planner-nice must be 0 to 19, got {}",
                a.planner_nice
            ));
        }
        let database_url = match a.database_url.as_deref().map(str::trim) {
            None | Some("") => None,
            Some(u) if u.starts_with("postgres://") || u.starts_with("postgresql://") => {
                Some(u.to_string())
            }
            Some(_) => {
                return Err(
                    "--database-url must be a postgres:// (or postgresql://) URL".to_string(),
                )
            }
        };
        let api_keys = match &a.api_keys_file {
            Some(p) => read_keys_file(p)?,
            None => Vec::new(),
        };
        // Refuses a clash of the file with --api-key at start-up.
        KeyRing::new(&api_keys, a.api_key.as_deref())?;
        if a.http_threads == Some(0) {
            return Err("--http-threads must be at least 1".into());
        }
        if a.rate_limit == Some(0) {
            return Err("--rate-limit must be at least 1 request per second".into());
        }
        let dicomweb_url = match a.dicomweb_url.as_deref().map(str::trim) {
            None | Some("") => None,
            Some(u) => {
                crate::service::delivery::dicomweb::check_base_url(u)
                    .map_err(|e| format!("--dicomweb-url: {e}"))?;
                Some(u.trim_end_matches('/').to_string())
            }
        };
        let mut base = Config::new(&a.data_dir);
        if database_url.is_some() {
            base = base.shared(database_url.clone());
        }
        let step_timeout = secs(a.step_timeout, "step-timeout")?;
        let max_step = secs(a.max_step_s, "max-step-s")?;
        if max_step >= step_timeout {
            // The step would be abandoned (504) before it could answer its best cut so far.
            return Err(format!(
                "--max-step-s ({} s) must be below --step-timeout ({} s)",
                a.max_step_s, a.step_timeout
            ));
        }
        Ok(Config {
            database_url,
            workers: a.workers.unwrap_or_else(cores),
            http_threads: a.http_threads.unwrap_or_else(cores),
            queue_capacity: a.queue_capacity,
            body_limit: a.body_limit,
            api_key: a.api_key.clone(),
            api_keys,
            rate_limit: a.rate_limit,
            trusted_proxies: a.trusted_proxy.clone(),
            cors_origins: a
                .cors_origin
                .iter()
                .map(|s| s.trim().to_string())
                .filter(|s| !s.is_empty())
                .collect(),
            request_timeout: secs(a.request_timeout, "request-timeout")?,
            step_timeout,
            static_dir: a.static_dir.clone(),
            lease: secs(a.lease_s, "lease-s")?,
            planner: PlannerPriority {
                sched: a.planner_sched,
                nice: a.planner_nice,
            },
            limits: Limits {
                max_job: secs(a.max_job_s, "max-job-s")?,
                max_step,
                max_memory: a.max_job_memory as u64,
                retention: secs(a.retention_s, "retention-s")?,
            },
            dicomweb_url,
            delivery: DeliveryConfig::try_from(&a.delivery)?,
            ..base
        })
    }
}

/// How often a running job's progress is written to a shared store: the other instances
/// show it as often as they poll.
pub const SHARED_PROGRESS_FLUSH: Duration = Duration::from_millis(500);

impl Config {
    /// This configuration on the PostgreSQL database `url` (None: the embedded store).
    pub fn shared(mut self, url: Option<String>) -> Config {
        self.progress_flush = if url.is_some() {
            SHARED_PROGRESS_FLUSH
        } else {
            Config::new(&self.data_dir).progress_flush
        };
        self.database_url = url;
        self
    }
}

/// Parses `10.0.0.0/8`, `192.0.2.7` or `::1` (an address is a network of one).
pub fn parse_net(s: &str) -> Result<IpNet, String> {
    let s = s.trim();
    s.parse::<IpNet>()
        .or_else(|_| s.parse::<IpAddr>().map(IpNet::from))
        .map_err(|_| format!("not an address or a CIDR network: {s:?}"))
}

/// Parses `16MiB`, `512KB`, `1048576` into bytes.
pub fn parse_size(s: &str) -> Result<usize, String> {
    let s = s.trim();
    let split = s.find(|c: char| !c.is_ascii_digit()).unwrap_or(s.len());
    let (num, unit) = s.split_at(split);
    let n: usize = num
        .parse()
        .map_err(|_| format!("not a size: {s:?} (e.g. 16MiB or 1048576)"))?;
    let mult: usize = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1,
        "k" | "kb" => 1000,
        "kib" => 1 << 10,
        "m" | "mb" => 1_000_000,
        "mib" => 1 << 20,
        "g" | "gb" => 1_000_000_000,
        "gib" => 1 << 30,
        u => return Err(format!("unknown size unit {u:?} in {s:?}")),
    };
    let v = n
        .checked_mul(mult)
        .ok_or_else(|| format!("size {s:?} is too large"))?;
    if v == 0 {
        return Err("the body limit must be at least 1 byte".into());
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_database_url_selects_postgres_and_must_say_so() {
        use clap::Parser;
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            serve: ServeArgs,
        }
        let args = |extra: &[&str]| {
            let mut v = vec!["serve"];
            v.extend_from_slice(extra);
            Cli::parse_from(v).serve
        };
        let sqlite = Config::try_from(&args(&[])).unwrap();
        assert_eq!(sqlite.database_url, None);
        assert_eq!(sqlite.progress_flush, Duration::from_secs(1));
        let url = "postgres://postgres@127.0.0.1:5432/postgres";
        let pg = Config::try_from(&args(&["--database-url", url])).unwrap();
        assert_eq!(pg.database_url.as_deref(), Some(url));
        assert_eq!(pg.progress_flush, SHARED_PROGRESS_FLUSH);
        let err = Config::try_from(&args(&["--database-url", "mysql://x"])).unwrap_err();
        assert!(err.contains("postgres://"), "{err}");
        // The planner threads: SCHED_IDLE by default; under normal, nice 10 by default,
        // 0 to 19 accepted.
        assert_eq!(sqlite.planner, PlannerPriority::default());
        assert_eq!(sqlite.planner.sched, PlannerSched::Idle);
        assert_eq!(sqlite.planner.nice, DEFAULT_PLANNER_NICE);
        let calm =
            Config::try_from(&args(&["--planner-sched", "normal", "--planner-nice", "0"])).unwrap();
        assert_eq!(
            calm.planner,
            PlannerPriority {
                sched: PlannerSched::Normal,
                nice: 0
            }
        );
        assert!(Cli::try_parse_from(["serve", "--planner-sched", "fifo"]).is_err());
        assert_eq!(sqlite.http_threads, cores());
        let one = Config::try_from(&args(&["--http-threads", "1"])).unwrap();
        assert_eq!(one.http_threads, 1);
        let err = Config::try_from(&args(&["--http-threads", "0"])).unwrap_err();
        assert!(err.contains("--http-threads"), "{err}");
        for bad in ["--planner-nice=-1", "--planner-nice=20"] {
            let err = Config::try_from(&args(&[bad])).unwrap_err();
            assert!(err.contains("--planner-nice"), "{bad}: {err}");
        }
    }

    #[test]
    fn sizes_parse_with_units() {
        assert_eq!(parse_size("16MiB"), Ok(DEFAULT_BODY_LIMIT));
        assert_eq!(parse_size("512KB"), Ok(512_000));
        assert_eq!(parse_size("1048576"), Ok(1 << 20));
        assert_eq!(parse_size("2 gib"), Ok(2 << 30));
        assert!(parse_size("lots").is_err());
        assert!(parse_size("3 parsecs").is_err());
        assert!(parse_size("0").is_err());
        assert_eq!(parse_size("4GiB"), Ok(DEFAULT_MAX_JOB_MEMORY));
    }

    #[test]
    fn trusted_proxies_are_addresses_or_networks() {
        use clap::Parser;
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            serve: ServeArgs,
        }
        assert_eq!(parse_net("192.0.2.7"), Ok("192.0.2.7/32".parse().unwrap()));
        assert_eq!(parse_net(" ::1 "), Ok("::1/128".parse().unwrap()));
        assert_eq!(parse_net("10.0.0.0/8"), Ok("10.0.0.0/8".parse().unwrap()));
        assert!(parse_net("10.0.0.0/33").is_err());
        assert!(parse_net("proxy.local").is_err());
        let cli = Cli::parse_from([
            "serve",
            "--trusted-proxy",
            "10.0.0.0/8,192.0.2.7",
            "--trusted-proxy",
            "::1",
        ]);
        let cfg = Config::try_from(&cli.serve).unwrap();
        assert_eq!(cfg.trusted_proxies.len(), 3);
        assert!(Cli::try_parse_from(["serve", "--trusted-proxy", "nope"]).is_err());
    }

    #[test]
    fn limits_take_their_flags_and_refuse_nonsense() {
        use clap::Parser;
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            serve: ServeArgs,
        }
        let cfg = |extra: &[&str]| {
            let mut v = vec!["serve"];
            v.extend_from_slice(extra);
            Config::try_from(&Cli::parse_from(v).serve)
        };
        let d = cfg(&[]).unwrap().limits;
        assert_eq!(d, Limits::default());
        assert_eq!(d.max_job, Duration::from_secs(900));
        assert_eq!(d.max_memory, 4 << 30);
        let l = cfg(&[
            "--max-job-s",
            "2.5",
            "--max-step-s",
            "1",
            "--max-job-memory",
            "512MiB",
            "--retention-s",
            "10",
        ])
        .unwrap()
        .limits;
        assert_eq!(l.max_job, Duration::from_millis(2500));
        assert_eq!(l.max_step, Duration::from_secs(1));
        assert_eq!(l.max_memory, 512 << 20);
        assert_eq!(l.retention, Duration::from_secs(10));
        assert!(cfg(&["--max-job-s", "0"])
            .unwrap_err()
            .contains("max-job-s"));
        assert!(cfg(&["--retention-s=-1"])
            .unwrap_err()
            .contains("retention-s"));
        // A step limit the step timeout would cut short is refused, naming both.
        let e = cfg(&["--max-step-s", "300", "--step-timeout", "300"]).unwrap_err();
        assert!(
            e.contains("--max-step-s") && e.contains("--step-timeout"),
            "{e}"
        );
        assert!(cfg(&["--max-step-s", "10", "--step-timeout", "20"]).is_ok());
    }

    #[test]
    fn a_dicomweb_url_is_an_http_root() {
        use clap::Parser;
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            serve: ServeArgs,
        }
        let cfg = |extra: &[&str]| {
            let mut v = vec!["serve"];
            v.extend_from_slice(extra);
            Config::try_from(&Cli::parse_from(v).serve)
        };
        assert_eq!(cfg(&[]).unwrap().dicomweb_url, None);
        let url = cfg(&["--dicomweb-url", "http://127.0.0.1:8042/dicom-web/"]).unwrap();
        assert_eq!(
            url.dicomweb_url.as_deref(),
            Some("http://127.0.0.1:8042/dicom-web")
        );
        assert_eq!(cfg(&["--dicomweb-url", " "]).unwrap().dicomweb_url, None);
        for bad in ["ftp://pacs/dicom-web", "pacs:8042", "http://pacs/?a=b"] {
            let e = cfg(&["--dicomweb-url", bad]).unwrap_err();
            assert!(e.contains("--dicomweb-url"), "{bad}: {e}");
        }
    }
}
