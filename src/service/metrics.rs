//! The service's counters and histograms, and their Prometheus text exposition (written by
//! hand; `GET /metrics` serves it). Job counts by state come from the store when scraped.

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use super::lock;
use super::store::JobState;

/// Upper bounds (s) of the job duration histogram.
const JOB_BUCKETS: [f64; 13] = [
    0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0, 1800.0, 7200.0,
];
/// Upper bounds (s) of the session step duration histogram: a robot waits on it.
const STEP_BUCKETS: [f64; 12] = [
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0,
];
/// Upper bounds (s) of the HTTP request duration histogram.
const HTTP_BUCKETS: [f64; 10] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.05, 0.1, 0.5, 1.0, 10.0,
];

#[derive(Debug, Clone, Default)]
struct Histogram {
    /// Per bucket (not cumulative); the last entry is +Inf.
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    fn observe(&mut self, bounds: &[f64], v: f64) {
        if self.counts.is_empty() {
            self.counts = vec![0; bounds.len() + 1];
        }
        let i = bounds.iter().position(|b| v <= *b).unwrap_or(bounds.len());
        self.counts[i] += 1;
        self.sum += v;
        self.count += 1;
    }

    fn render(&self, out: &mut String, name: &str, labels: &str, bounds: &[f64]) {
        let sep = if labels.is_empty() { "" } else { "," };
        let mut cum = 0;
        for (i, b) in bounds.iter().enumerate() {
            cum += self.counts.get(i).copied().unwrap_or(0);
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {cum}");
        }
        let _ = writeln!(
            out,
            "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {}",
            self.count
        );
        let _ = writeln!(out, "{name}_sum{{{labels}}} {}", self.sum);
        let _ = writeln!(out, "{name}_count{{{labels}}} {}", self.count);
    }
}

/// The requests of one route: counts by method and status, and their durations.
#[derive(Debug, Default)]
struct RouteStats {
    /// (method, status, count): a route sees few of each, so a short list.
    counts: Vec<(String, u16, u64)>,
    durations: Histogram,
}

/// The service's own counters.
pub struct Metrics {
    /// route -> its requests. One lock and, once a route, method and status have been
    /// seen, no allocation per request.
    http: Mutex<HashMap<String, RouteStats>>,
    job_durations: Mutex<HashMap<JobState, Histogram>>,
    pub session_steps: AtomicU64,
    /// Planner kind -> how long its session decisions took.
    step_durations: Mutex<BTreeMap<&'static str, Histogram>>,
    /// Requests refused with 429 by the per-key rate limit (`--rate-limit`).
    pub rate_limited: AtomicU64,
    /// Finished jobs the retention sweep deleted.
    pub retention_jobs: AtomicU64,
    /// Ended or idle sessions the retention sweep deleted.
    pub retention_sessions: AtomicU64,
    started: Instant,
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics {
            http: Mutex::default(),
            job_durations: Mutex::default(),
            session_steps: AtomicU64::new(0),
            step_durations: Mutex::default(),
            rate_limited: AtomicU64::new(0),
            retention_jobs: AtomicU64::new(0),
            retention_sessions: AtomicU64::new(0),
            started: Instant::now(),
        }
    }
}

/// Gauges read at scrape time.
pub struct Gauges {
    pub jobs: HashMap<JobState, u64>,
    pub queue_capacity: usize,
    pub workers: usize,
    pub workers_busy: usize,
    pub sessions: u64,
    /// This process's instance id (the owner of the jobs it runs).
    pub instance: String,
    /// `sqlite` or `postgres`.
    pub store: &'static str,
}

fn escape(s: &str) -> String {
    s.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

impl Metrics {
    pub fn record_http(&self, method: &str, route: &str, status: u16, took: Duration) {
        let mut http = lock(&self.http);
        let r = match http.get_mut(route) {
            Some(r) => r,
            None => http.entry(route.to_string()).or_default(),
        };
        match r
            .counts
            .iter_mut()
            .find(|(m, s, _)| *s == status && m == method)
        {
            Some((_, _, n)) => *n += 1,
            None => r.counts.push((method.to_string(), status, 1)),
        }
        r.durations.observe(&HTTP_BUCKETS, took.as_secs_f64());
    }

    pub fn record_job(&self, state: JobState, took: Duration) {
        lock(&self.job_durations)
            .entry(state)
            .or_default()
            .observe(&JOB_BUCKETS, took.as_secs_f64());
    }

    /// A session decision (a step, or a session's first cut) of a `planner` kind.
    pub fn record_session_step(&self, planner: &'static str, took: Duration) {
        lock(&self.step_durations)
            .entry(planner)
            .or_default()
            .observe(&STEP_BUCKETS, took.as_secs_f64());
    }

    pub fn render(&self, g: &Gauges) -> String {
        let mut out = String::with_capacity(4096);
        // The job gauges come from the store, which N instances may share; the rest is
        // this instance's, told apart by its id.
        let _ = writeln!(
            out,
            "# HELP ablation_instance_info This instance and its store.\n# TYPE ablation_instance_info gauge\n\
             ablation_instance_info{{instance=\"{}\",store=\"{}\"}} 1",
            escape(&g.instance),
            g.store
        );
        out.push_str(
            "# HELP ablation_jobs Jobs in the store by state.\n# TYPE ablation_jobs gauge\n",
        );
        for s in JobState::ALL {
            let _ = writeln!(
                out,
                "ablation_jobs{{state=\"{}\"}} {}",
                s.as_str(),
                g.jobs.get(&s).copied().unwrap_or(0)
            );
        }
        let queued = g.jobs.get(&JobState::Queued).copied().unwrap_or(0);
        let _ = write!(
            out,
            "# HELP ablation_queue_depth Jobs waiting for a worker.\n# TYPE ablation_queue_depth gauge\nablation_queue_depth {queued}\n\
             # HELP ablation_queue_capacity Most jobs that may wait.\n# TYPE ablation_queue_capacity gauge\nablation_queue_capacity {}\n\
             # HELP ablation_workers Planner worker threads.\n# TYPE ablation_workers gauge\nablation_workers {}\n\
             # HELP ablation_workers_busy Worker threads running a job.\n# TYPE ablation_workers_busy gauge\nablation_workers_busy {}\n\
             # HELP ablation_sessions Feedback sessions in the store.\n# TYPE ablation_sessions gauge\nablation_sessions {}\n\
             # HELP ablation_session_steps_total Feedback-session decisions made.\n# TYPE ablation_session_steps_total counter\nablation_session_steps_total {}\n\
             # HELP ablation_http_rate_limited_total Requests refused by the per-key rate limit.\n# TYPE ablation_http_rate_limited_total counter\nablation_http_rate_limited_total {}\n\
             # HELP ablation_uptime_seconds Seconds since the service started.\n# TYPE ablation_uptime_seconds gauge\nablation_uptime_seconds {:.3}\n",
            g.queue_capacity,
            g.workers,
            g.workers_busy,
            g.sessions,
            self.session_steps.load(Ordering::Relaxed),
            self.rate_limited.load(Ordering::Relaxed),
            self.started.elapsed().as_secs_f64()
        );
        let _ = write!(
            out,
            "# HELP ablation_retention_deleted_total Records the retention sweep of this instance deleted.\n\
             # TYPE ablation_retention_deleted_total counter\n\
             ablation_retention_deleted_total{{kind=\"job\"}} {}\n\
             ablation_retention_deleted_total{{kind=\"session\"}} {}\n",
            self.retention_jobs.load(Ordering::Relaxed),
            self.retention_sessions.load(Ordering::Relaxed)
        );
        out.push_str(
            "# HELP ablation_job_duration_seconds Run time of finished jobs, by final state.\n\
             # TYPE ablation_job_duration_seconds histogram\n",
        );
        let jobs = lock(&self.job_durations).clone();
        for s in JobState::ALL {
            if let Some(h) = jobs.get(&s) {
                h.render(
                    &mut out,
                    "ablation_job_duration_seconds",
                    &format!("state=\"{}\"", s.as_str()),
                    &JOB_BUCKETS,
                );
            }
        }
        out.push_str(
            "# HELP ablation_session_step_seconds Time a session decision took, by planner.\n\
             # TYPE ablation_session_step_seconds histogram\n",
        );
        for (p, h) in lock(&self.step_durations).clone() {
            let labels = format!("planner=\"{}\"", escape(p));
            h.render(
                &mut out,
                "ablation_session_step_seconds",
                &labels,
                &STEP_BUCKETS,
            );
        }
        out.push_str(
            "# HELP ablation_http_requests_total HTTP requests by method, route and status.\n\
             # TYPE ablation_http_requests_total counter\n",
        );
        // Sorted (by method, route, status; then by route) so that scrapes read alike.
        let (counts, durations) = {
            let http = lock(&self.http);
            let mut counts: Vec<(String, String, u16, u64)> = http
                .iter()
                .flat_map(|(r, st)| {
                    st.counts
                        .iter()
                        .map(move |(m, s, n)| (m.clone(), r.clone(), *s, *n))
                })
                .collect();
            counts.sort_unstable();
            let durations: BTreeMap<String, Histogram> = http
                .iter()
                .map(|(r, st)| (r.clone(), st.durations.clone()))
                .collect();
            (counts, durations)
        };
        for (m, r, s, n) in &counts {
            let _ = writeln!(
                out,
                "ablation_http_requests_total{{method=\"{}\",route=\"{}\",status=\"{s}\"}} {n}",
                escape(m),
                escape(r)
            );
        }
        out.push_str(
            "# HELP ablation_http_request_duration_seconds Time to the response head, by route.\n\
             # TYPE ablation_http_request_duration_seconds histogram\n",
        );
        for (r, h) in &durations {
            h.render(
                &mut out,
                "ablation_http_request_duration_seconds",
                &format!("route=\"{}\"", escape(r)),
                &HTTP_BUCKETS,
            );
        }
        out
    }
}
