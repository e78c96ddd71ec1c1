//! Receding-horizon control (docs/model.md, "Receding horizon"): a job's request and
//! result, and the two ways to run it: [`feedforward`] (plan everything on the nominal
//! model, then execute) and [`feedback`] (execute one cut, observe, re-plan: the one step
//! that the service's sessions call too). [`plant`] is the simulator that stands in for the
//! robot and its sensor.

pub mod belief;
pub mod cost;
pub mod deliver;
pub mod feedback;
pub mod feedforward;
pub mod identify;
pub mod model_check;
pub mod plant;
pub mod reading;
pub mod repair;
pub mod sensor;
pub mod tunnel;

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::metrics::{self, Metrics};
use crate::model::problem::{FieldError, ProblemSpec, ValidationError};
use crate::model::{Cut, Problem};
use crate::planner::{PlannerSpec, Steering};

pub use plant::{Plant, PlantSpec};
pub use repair::Replan;

/// Default seed when a job names none: plans are reproducible even then.
pub const DEFAULT_SEED: u64 = 1;

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Plan the whole sequence on the nominal model, then execute it without correction.
    #[default]
    Feedforward,
    /// Execute only the first cut of each plan, observe, re-plan.
    Feedback,
}

/// `control` of a job. Without `plant`, the plant is the nominal model itself.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlSpec {
    #[serde(default)]
    pub mode: Mode,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plant: Option<PlantSpec>,
    /// Feedback only: identify the tissue online and plan with the estimate, safe for its
    /// credible box (docs/model.md 5.5). Default true in feedback; `false` plans every cut
    /// with the nominal tissue and the fixed lead box, as the paper.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub identify: Option<bool>,
    /// The relative uncertainty of beta and phi the identification starts from (default 0.2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertainty: Option<f64>,
    /// The sensor's noise sd, mm, when known (default: the simulated plant's `noise_std`;
    /// without either, estimated from the residuals).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_std: Option<f64>,
    /// Feedback only: cuts executed between two observations, the first `observe_every`
    /// cuts of each re-plan (integer in 1..=[`MAX_OBSERVE_EVERY`]). Default
    /// ([`Observe::default_for`]): 1 in 2-D (observe after every cut); in 3-D one cut at a
    /// time until the tissue estimate has settled, then every cut of each re-plan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub observe_every: Option<usize>,
    /// Feedback with identification only: while the estimate's larger relative sd (of beta
    /// or phi) exceeds this, the executed cut is strengthened where no tissue of the
    /// credible box can cut below the objective with it, to spread the regressor
    /// (docs/model.md 5.5, "Excitation"). 0 turns it off; default [`DEFAULT_EXCITE`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub excite: Option<f64>,
    /// Feedback only: how each decision re-plans (docs/model.md, "Plan repair"): `repair`
    /// repairs the rest of the last plan and plans in full only when the repair falls
    /// short; `full` (default) plans in full after every observation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replan: Option<Replan>,
}

/// Default `control.excite`: excite while beta's or phi's relative sd exceeds 1 %.
pub const DEFAULT_EXCITE: f64 = 0.01;

/// The largest `observe_every` accepted (the default cut budget: a batch never needs more).
pub const MAX_OBSERVE_EVERY: usize = crate::planner::DEFAULT_MAX_CUTS;

/// How many cuts a feedback controller executes between two observations, resolved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Observe {
    /// The first n cuts of every re-plan (n >= 1; 1 is the paper's loop).
    Every(usize),
    /// One cut per re-plan until the tissue estimate has settled (or a few cuts have run,
    /// or without identification at once), then every cut of each re-plan: the 3-D default.
    Settled,
}

impl Observe {
    /// The default of a problem: one cut at a time in 2-D (the paper's loop: a re-plan is
    /// cheap there), [`Observe::Settled`] in 3-D, where a plan holds thousands of cuts.
    pub fn default_for(problem: &Problem) -> Observe {
        if problem.is_3d() {
            Observe::Settled
        } else {
            Observe::Every(1)
        }
    }
}

/// Default relative uncertainty of the tissue for identification.
pub const DEFAULT_UNCERTAINTY: f64 = 0.2;

/// Identification as a job resolved it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IdentifySpec {
    pub uncertainty: f64,
    /// The sensor's noise sd when known, mm.
    pub noise_sd: Option<f64>,
    /// Excite while the estimate's larger relative sd exceeds this (0: never).
    pub excite: f64,
}

/// The job of `ablation-planner plan` and `POST /v1/jobs`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanJob {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub problem: Option<ProblemSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scenario: Option<String>,
    #[serde(default)]
    pub planner: PlannerSpec,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control: Option<ControlSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Wall-clock limit of the plan, s (> 0): past it the plan stops with its best so far
    /// and `stats.stop_reason` says `deadline`. The service caps it by `--max-job-s`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deadline_s: Option<f64>,
    /// The service only: a signed webhook POSTed when the job ends.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub callback: Option<deliver::Callback>,
    /// The service only: exports pushed to other systems once the job succeeds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deliver: Option<deliver::Deliver>,
}

/// The largest `deadline_s` a job may give, s (a year: beyond it the number is a mistake).
pub const MAX_DEADLINE_S: f64 = 3.2e7;

/// A job whose every field has been checked and resolved.
#[derive(Debug, Clone)]
pub struct ValidJob {
    pub problem: Problem,
    pub planner: PlannerSpec,
    pub mode: Mode,
    /// The plant cuts are executed on; None = the nominal model, noise-free.
    pub plant: Option<Plant>,
    pub seed: u64,
    /// Online identification of the tissue (feedback only).
    pub identify: Option<IdentifySpec>,
    /// The job's own time limit, counted from the start of [`run_plan`].
    pub deadline: Option<Duration>,
    /// Cuts between observations (feedback only).
    pub observe: Observe,
    /// How feedback decisions re-plan.
    pub replan: Replan,
}

impl PlanJob {
    pub fn validate(&self) -> Result<ValidJob, ValidationError> {
        let problem = crate::job::resolve(&self.problem, &self.scenario)?;
        let mut errors = Vec::new();
        if let Err(e) = self.planner.validate(&problem) {
            errors.extend(e.errors);
        }
        let control = self.control.clone().unwrap_or_default();
        let seed = self.seed.unwrap_or(DEFAULT_SEED);
        let plant = match &control.plant {
            None => None,
            Some(p) => match p.resolve(&problem, seed) {
                Ok(p) => Some(p),
                Err(e) => {
                    errors.extend(e.prefixed("control.plant").errors);
                    None
                }
            },
        };
        let identify = control.identify(&plant, &mut errors);
        let observe = control.observe(&problem, &mut errors);
        if control.replan.is_some() && control.mode != Mode::Feedback {
            errors.push(FieldError {
                field: "control.replan".into(),
                message: "re-planning needs feedback (mode: feedback): feed-forward plans once"
                    .into(),
            });
        }
        let deadline = match self.deadline_s {
            None => None,
            Some(d) if d.is_finite() && d > 0.0 && d <= MAX_DEADLINE_S => {
                Some(Duration::from_secs_f64(d))
            }
            Some(d) => {
                errors.push(FieldError {
                    field: "deadline_s".into(),
                    message: format!(
                        "must be a number of seconds > 0 and at most {MAX_DEADLINE_S:e}, got {d}"
                    ),
                });
                None
            }
        };
        if !errors.is_empty() {
            return Err(ValidationError { errors });
        }
        Ok(ValidJob {
            problem,
            planner: self.planner.clone(),
            mode: control.mode,
            plant,
            seed,
            identify,
            deadline,
            observe,
            replan: control.replan.unwrap_or_default(),
        })
    }
}

impl ControlSpec {
    /// The observation schedule this control asks for, `observe_every` checked.
    fn observe(&self, problem: &Problem, errors: &mut Vec<FieldError>) -> Observe {
        let Some(n) = self.observe_every else {
            return Observe::default_for(problem);
        };
        if !(1..=MAX_OBSERVE_EVERY).contains(&n) {
            errors.push(FieldError {
                field: "control.observe_every".into(),
                message: format!("must be an integer in 1..={MAX_OBSERVE_EVERY}, got {n}"),
            });
        } else if self.mode != Mode::Feedback {
            errors.push(FieldError {
                field: "control.observe_every".into(),
                message: "observations need feedback (mode: feedback): feed-forward never observes"
                    .into(),
            });
        }
        Observe::Every(n.clamp(1, MAX_OBSERVE_EVERY))
    }

    /// The identification this control asks for, its fields checked.
    fn identify(
        &self,
        plant: &Option<Plant>,
        errors: &mut Vec<FieldError>,
    ) -> Option<IdentifySpec> {
        let u = self.uncertainty.unwrap_or(DEFAULT_UNCERTAINTY);
        if !u.is_finite() || !(0.0..0.5).contains(&u) || u == 0.0 {
            errors.push(FieldError {
                field: "control.uncertainty".into(),
                message: format!("must lie in (0, 0.5), got {u}"),
            });
        }
        if let Some(n) = self.noise_std {
            if !n.is_finite() || !(0.0..=1e3).contains(&n) {
                errors.push(FieldError {
                    field: "control.noise_std".into(),
                    message: format!("must be a finite number in [0, 1000] mm, got {n}"),
                });
            }
        }
        let excite = self.excite.unwrap_or(DEFAULT_EXCITE);
        if !excite.is_finite() || !(0.0..=1.0).contains(&excite) {
            errors.push(FieldError {
                field: "control.excite".into(),
                message: format!("must lie in [0, 1] (0: no excitation), got {excite}"),
            });
        }
        let on = self.identify.unwrap_or(self.mode == Mode::Feedback);
        if self.identify == Some(true) && self.mode != Mode::Feedback {
            errors.push(FieldError {
                field: "control.identify".into(),
                message:
                    "identification needs feedback (mode: feedback): feed-forward never observes"
                        .into(),
            });
        }
        if self.excite.is_some() && !(on && self.mode == Mode::Feedback) {
            errors.push(FieldError {
                field: "control.excite".into(),
                message: "excitation needs identifying feedback (mode: feedback, identify: true)"
                    .into(),
            });
        }
        (on && self.mode == Mode::Feedback).then(|| IdentifySpec {
            uncertainty: u,
            noise_sd: self
                .noise_std
                .or_else(|| plant.as_ref().map(|p| p.noise_std)),
            excite: excite.clamp(0.0, 1.0),
        })
    }
}

/// How and why a plan stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// A round improved C* by less than eps_c of the initial C*.
    Converged,
    /// The plan reached max_cuts.
    MaxCuts,
    /// The plan reached max_rounds.
    MaxRounds,
    /// The cancel flag was set; the result is the best plan found so far.
    Cancelled,
    /// The job's deadline (`deadline_s`, capped by the server's `--max-job-s`) passed; the
    /// result is the best plan found so far.
    Deadline,
}

impl StopReason {
    /// Why a steering asked to stop: its cancel flag, else its deadline.
    pub fn stopped(steer: &Steering) -> StopReason {
        if steer.cancel_requested() {
            StopReason::Cancelled
        } else {
            StopReason::Deadline
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub nodes_expanded: u64,
    /// Planning rounds; in feedback, the decisions that ran the planner.
    pub rounds: usize,
    pub runtime_s: f64,
    pub stop_reason: StopReason,
    /// Feedback only: measurements taken, one per executed batch (one per cut unless
    /// `observe_every` batches them); the cuts are `cuts`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub observations: Option<usize>,
}

/// The result of a plan: cuts in execution order, the final surface (the plant's, when a
/// plant or feedback is used), its metrics, and what the work took.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanResult {
    pub cuts: Vec<Cut>,
    pub points: Vec<[f64; 3]>,
    pub metrics: Metrics,
    pub stats: Stats,
    /// Feedback with identification: the tissue estimate at the end and after every cut.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub identification: Option<identify::Identification>,
    /// Feedback only: whether the model explained the observations (docs/model.md 5.6).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_check: Option<model_check::ModelCheckReport>,
}

/// Runs a job to the end (or to cancellation, or to its deadline: the job's own
/// `deadline_s` or the steering's, whichever comes first) and reports progress on the way.
pub fn run_plan(job: &ValidJob, steer: &Steering) -> PlanResult {
    let t0 = Instant::now();
    let steer = &steer.with_deadline(job.deadline.and_then(|d| t0.checked_add(d)));
    let p = &job.problem;
    let (cuts, truth, rounds, work, stop, identification, observations, check) = match job.mode {
        Mode::Feedforward => {
            let r = feedforward::run(job, steer);
            (r.cuts, r.truth, r.rounds, r.work, r.stop, None, None, None)
        }
        Mode::Feedback => {
            let r = feedback::run(job, steer);
            let (rounds, work) = (r.state.rounds, r.state.work);
            let seen = Some(r.observations);
            (
                r.cuts,
                r.truth,
                rounds,
                work,
                r.stop,
                r.identification,
                seen,
                Some(r.model_check),
            )
        }
    };
    let lambda = job.planner.horizon().lambda;
    let m = metrics::evaluate(p, &p.initial_surface(), &truth, lambda);
    PlanResult {
        cuts,
        points: truth.to_triples(),
        metrics: m,
        stats: Stats {
            nodes_expanded: work,
            rounds,
            runtime_s: t0.elapsed().as_secs_f64(),
            stop_reason: stop,
            observations,
        },
        identification,
        model_check: check,
    }
}

/// Convenience for tests and the CLI: validate and run without cancellation.
pub fn plan(job: &PlanJob) -> Result<PlanResult, ValidationError> {
    let v = job.validate()?;
    Ok(crate::planner::unsteered(|s| run_plan(&v, s)))
}

/// Parses a job, naming the exact field on failure (see [`parse_request`]).
pub fn parse_job(value: serde_json::Value) -> Result<PlanJob, ValidationError> {
    parse_request(value)
}

/// Parses a request that holds a `planner` (a job, a session), naming the exact field on
/// failure, inside `planner` too: serde buffers internally tagged enums, which loses the path
/// below the tag, so a bad planner object is parsed again by its kind.
pub fn parse_request<T: serde::de::DeserializeOwned>(
    value: serde_json::Value,
) -> Result<T, ValidationError> {
    use crate::model::problem::from_value;
    let planner = value.get("planner").cloned();
    from_value::<T>(value).map_err(|e| {
        let at_planner = e.errors.iter().any(|f| f.field == "planner");
        match (at_planner, planner) {
            (true, Some(p)) => planner_error(p).unwrap_or(e),
            _ => e,
        }
    })
}

/// The precise error of a planner object, if its kind is known.
fn planner_error(mut p: serde_json::Value) -> Option<ValidationError> {
    use crate::model::problem::from_value;
    use crate::planner::{GraphParams, NlpParams};
    let kind = p
        .as_object_mut()?
        .remove("kind")
        .unwrap_or_else(|| crate::planner::spec::DEFAULT_KIND.into());
    let err = match kind.as_str()? {
        "graph-search" => from_value::<GraphParams>(p).err(),
        "nonlinear-opt" => from_value::<NlpParams>(p).err(),
        _ => None,
    }?;
    Some(err.prefixed("planner"))
}
