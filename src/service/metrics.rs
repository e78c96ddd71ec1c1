//! The service's counters and histograms in a `prometheus-client` registry (`GET /metrics`
//! encodes it as OpenMetrics text). The job counts by state and the other gauges are read
//! from the store and the workers when scraped ([`Gauges`]), then set and encoded.
//!
//! To add a metric: a field here, one `register` line in [`Metrics::default`], and the
//! call that records it where the event happens.

use std::sync::atomic::AtomicU64;
use std::time::{Duration, Instant};

use prometheus_client::encoding::text::encode;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;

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

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RequestLabels {
    method: String,
    route: String,
    status: u16,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RouteLabel {
    route: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StateLabel {
    state: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct PlannerLabel {
    planner: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct KindLabel {
    kind: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct DeliveryLabels {
    target: &'static str,
    outcome: &'static str,
}

/// The targets and outcomes deliveries are counted by (all shown from the first scrape).
const DELIVERY_TARGETS: [&str; 2] = ["webhook", "dicomweb"];
const DELIVERY_OUTCOMES: [&str; 3] = ["delivered", "retried", "failed"];

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct InstanceLabels {
    instance: String,
    store: &'static str,
}

type Histograms<L> = Family<L, Histogram, fn() -> Histogram>;

/// The service's own metrics and the registry that encodes them.
pub struct Metrics {
    registry: Registry,
    http_requests: Family<RequestLabels, Counter>,
    http_durations: Histograms<RouteLabel>,
    job_durations: Histograms<StateLabel>,
    /// Feedback-session decisions made.
    pub session_steps: Counter,
    /// How long session decisions took, by planner kind.
    step_durations: Histograms<PlannerLabel>,
    /// Requests refused with 429 by the rate limit (`--rate-limit`).
    pub rate_limited: Counter,
    /// Records the retention sweep deleted, by kind (`job`, `session`).
    retention_deleted: Family<KindLabel, Counter>,
    /// Delivery attempts by target and outcome (`retried`: failed, another follows).
    deliveries: Family<DeliveryLabels, Counter>,
    // Set from [`Gauges`] at scrape time.
    instance: Family<InstanceLabels, Gauge>,
    jobs: Family<StateLabel, Gauge>,
    queue_depth: Gauge,
    queue_capacity: Gauge,
    workers: Gauge,
    workers_busy: Gauge,
    sessions: Gauge,
    uptime: Gauge<f64, AtomicU64>,
    started: Instant,
}

impl Default for Metrics {
    fn default() -> Self {
        let mut r = Registry::with_prefix("ablation");
        let m = Metrics {
            http_requests: Family::default(),
            http_durations: Family::new_with_constructor(|| Histogram::new(HTTP_BUCKETS)),
            job_durations: Family::new_with_constructor(|| Histogram::new(JOB_BUCKETS)),
            session_steps: Counter::default(),
            step_durations: Family::new_with_constructor(|| Histogram::new(STEP_BUCKETS)),
            rate_limited: Counter::default(),
            retention_deleted: Family::default(),
            deliveries: Family::default(),
            instance: Family::default(),
            jobs: Family::default(),
            queue_depth: Gauge::default(),
            queue_capacity: Gauge::default(),
            workers: Gauge::default(),
            workers_busy: Gauge::default(),
            sessions: Gauge::default(),
            uptime: Gauge::default(),
            started: Instant::now(),
            registry: Registry::default(),
        };
        // The job gauges come from the store, which N instances may share; the rest is
        // this instance's, told apart by its id.
        r.register(
            "instance_info",
            "This instance and its store",
            m.instance.clone(),
        );
        r.register("jobs", "Jobs in the store by state", m.jobs.clone());
        r.register(
            "queue_depth",
            "Jobs waiting for a worker",
            m.queue_depth.clone(),
        );
        r.register(
            "queue_capacity",
            "Most jobs that may wait",
            m.queue_capacity.clone(),
        );
        r.register("workers", "Planner worker threads", m.workers.clone());
        r.register(
            "workers_busy",
            "Worker threads running a job",
            m.workers_busy.clone(),
        );
        r.register(
            "sessions",
            "Feedback sessions in the store",
            m.sessions.clone(),
        );
        r.register(
            "session_steps",
            "Feedback-session decisions made",
            m.session_steps.clone(),
        );
        r.register(
            "session_step_seconds",
            "Time of a session decision (observation in, next cut out), by planner",
            m.step_durations.clone(),
        );
        r.register(
            "http_rate_limited",
            "Requests refused by the rate limit",
            m.rate_limited.clone(),
        );
        r.register(
            "uptime_seconds",
            "Seconds since the service started",
            m.uptime.clone(),
        );
        r.register(
            "retention_deleted",
            "Records the retention sweep of this instance deleted",
            m.retention_deleted.clone(),
        );
        r.register(
            "deliveries",
            "Delivery attempts of this instance, by target and outcome",
            m.deliveries.clone(),
        );
        r.register(
            "job_duration_seconds",
            "Run time of finished jobs, by final state",
            m.job_durations.clone(),
        );
        r.register(
            "http_requests",
            "HTTP requests by method, route and status",
            m.http_requests.clone(),
        );
        r.register(
            "http_request_duration_seconds",
            "Time to the response head, by route",
            m.http_durations.clone(),
        );
        Metrics { registry: r, ..m }
    }
}

/// Gauges read at scrape time.
pub struct Gauges {
    pub jobs: std::collections::HashMap<JobState, u64>,
    pub queue_capacity: usize,
    pub workers: usize,
    pub workers_busy: usize,
    pub sessions: u64,
    /// This process's instance id (the owner of the jobs it runs).
    pub instance: String,
    /// `sqlite` or `postgres`.
    pub store: &'static str,
}

/// A count as a gauge's value (saturating: no count comes near it).
fn int(n: impl TryInto<i64>) -> i64 {
    n.try_into().unwrap_or(i64::MAX)
}

impl Metrics {
    /// A session decision by a `planner` that took `took`.
    pub fn record_session_step(&self, planner: &'static str, took: Duration) {
        self.step_durations
            .get_or_create(&PlannerLabel { planner })
            .observe(took.as_secs_f64());
    }

    pub fn record_http(&self, method: &str, route: &str, status: u16, took: Duration) {
        let labels = RequestLabels {
            method: method.to_string(),
            route: route.to_string(),
            status,
        };
        self.http_requests.get_or_create(&labels).inc();
        let route = RouteLabel {
            route: labels.route,
        };
        self.http_durations
            .get_or_create(&route)
            .observe(took.as_secs_f64());
    }

    pub fn record_job(&self, state: JobState, took: Duration) {
        let state = StateLabel {
            state: state.as_str(),
        };
        self.job_durations
            .get_or_create(&state)
            .observe(took.as_secs_f64());
    }

    /// Counts what one retention sweep deleted.
    pub fn record_retention(&self, jobs: u64, sessions: u64) {
        for (kind, n) in [("job", jobs), ("session", sessions)] {
            self.retention_deleted
                .get_or_create(&KindLabel { kind })
                .inc_by(n);
        }
    }

    /// One delivery attempt: `delivered`, `retried` (failed, another follows) or `failed`
    /// (the last).
    pub fn record_delivery(&self, target: &'static str, outcome: &'static str) {
        self.deliveries
            .get_or_create(&DeliveryLabels { target, outcome })
            .inc();
    }

    /// The OpenMetrics text of every metric, with the gauges set from `g`.
    pub fn render(&self, g: &Gauges) -> String {
        let instance = InstanceLabels {
            instance: g.instance.clone(),
            store: g.store,
        };
        self.instance.get_or_create(&instance).set(1);
        for s in JobState::ALL {
            let n = g.jobs.get(&s).copied().unwrap_or(0);
            self.jobs
                .get_or_create(&StateLabel { state: s.as_str() })
                .set(int(n));
        }
        let queued = g.jobs.get(&JobState::Queued).copied().unwrap_or(0);
        self.queue_depth.set(int(queued));
        self.queue_capacity.set(int(g.queue_capacity));
        self.workers.set(int(g.workers));
        self.workers_busy.set(int(g.workers_busy));
        self.sessions.set(int(g.sessions));
        self.uptime.set(self.started.elapsed().as_secs_f64());
        // Both kinds show from the first scrape, at 0 until a sweep deletes something.
        self.record_retention(0, 0);
        for target in DELIVERY_TARGETS {
            for outcome in DELIVERY_OUTCOMES {
                self.deliveries
                    .get_or_create(&DeliveryLabels { target, outcome })
                    .inc_by(0);
            }
        }
        let mut out = String::with_capacity(4096);
        // Writing to a String cannot fail.
        let _ = encode(&mut out, &self.registry);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_exposition_names_every_metric_once_with_its_samples() {
        let m = Metrics::default();
        m.record_http("GET", "/v1/jobs/{id}", 404, Duration::from_millis(2));
        m.record_http("GET", "/v1/jobs/{id}", 404, Duration::from_millis(3));
        m.record_job(JobState::Succeeded, Duration::from_secs(2));
        m.session_steps.inc();
        m.record_retention(3, 1);
        m.record_delivery("webhook", "retried");
        let g = Gauges {
            jobs: [(JobState::Queued, 4)].into_iter().collect(),
            queue_capacity: 1024,
            workers: 2,
            workers_busy: 1,
            sessions: 5,
            instance: "i-\"1\"".into(),
            store: "sqlite",
        };
        let text = m.render(&g);
        for needle in [
            "ablation_instance_info{instance=\"i-\\\"1\\\"\",store=\"sqlite\"} 1\n",
            "ablation_jobs{state=\"queued\"} 4\n",
            "ablation_jobs{state=\"running\"} 0\n",
            "ablation_queue_depth 4\n",
            "ablation_queue_capacity 1024\n",
            "ablation_workers 2\n",
            "ablation_workers_busy 1\n",
            "ablation_sessions 5\n",
            "ablation_session_steps_total 1\n",
            "ablation_http_rate_limited_total 0\n",
            "ablation_retention_deleted_total{kind=\"job\"} 3\n",
            "ablation_retention_deleted_total{kind=\"session\"} 1\n",
            "ablation_deliveries_total{target=\"webhook\",outcome=\"retried\"} 1\n",
            "ablation_deliveries_total{target=\"dicomweb\",outcome=\"delivered\"} 0\n",
            "# TYPE ablation_job_duration_seconds histogram\n",
            "ablation_job_duration_seconds_bucket{le=\"1.0\",state=\"succeeded\"} 0\n",
            "ablation_job_duration_seconds_bucket{le=\"2.5\",state=\"succeeded\"} 1\n",
            "ablation_job_duration_seconds_count{state=\"succeeded\"} 1\n",
            "ablation_http_requests_total{method=\"GET\",route=\"/v1/jobs/{id}\",status=\"404\"} 2\n",
            "ablation_http_request_duration_seconds_count{route=\"/v1/jobs/{id}\"} 2\n",
            "# TYPE ablation_uptime_seconds gauge\n",
            "# EOF\n",
        ] {
            assert!(text.contains(needle), "no {needle:?} in\n{text}");
        }
        assert_eq!(text.matches("# TYPE ablation_jobs gauge").count(), 1);
    }
}
