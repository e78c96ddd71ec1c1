//! The nonlinear planner's request parameters, their validation (including the guard on
//! the number of beam-point pairs), and the settings a round runs with.

use serde::{Deserialize, Serialize};

use crate::model::kernel::{crater_radius, support_radius};
use crate::model::problem::{FieldError, ValidationError};
use crate::model::Problem;
use crate::planner::check_uncertainty;
use crate::planner::policy::widest_lead_robust;
use crate::planner::spec::{Horizon, PlannerParams};

/// Default outer (sequential QP) iterations per start and round.
pub const DEFAULT_MAX_ITER: usize = 200;
/// Default relative objective decrease below which a start stops.
pub const DEFAULT_TOL: f64 = 1e-6;
/// Number of built-in starting guesses.
pub const START_COUNT: usize = 5;
/// Default number of starts run.
pub const DEFAULT_STARTS: usize = 2;
/// Default cap on the number of beam-point pairs (a memory guard: each pair is held by
/// location and by point, some 50 bytes in all).
pub const DEFAULT_MAX_PAIRS: usize = 20_000_000;
/// Uncertainties are clamped below this (validation keeps them below 0.5): the box's low
/// corner stays a tissue with positive beta and phi.
const MAX_UNCERTAINTY: f64 = 0.49;

/// Parameters of `{"kind": "nonlinear-opt", ...}`; every field optional.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NlpParams {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lambda: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eps_c: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_cuts: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_rounds: Option<usize>,
    /// Outer (sequential QP) iterations per start and round (default 200).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_iter: Option<usize>,
    /// How many of the built-in starting guesses to run, 1..=5 (default 2), in parallel;
    /// the best is kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub starts: Option<usize>,
    /// A start stops once accepted steps improve |D - D_d|^2 by less than `tol` times its
    /// value at E = 0, three times running (default 1e-6).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tol: Option<f64>,
    /// Pseudo-constraint (docs/model.md 5.4), as in graph search: plan against the floor raised
    /// this fraction of the way towards the objective, z_c + f (max(z_d, z_c) - z_c);
    /// 0 (default) = the true floor, 1 = never cut below the objective.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pseudo_constraint: Option<f64>,
    /// Robust constraint (docs/model.md 5.4): the relative uncertainty u of the tissue, in
    /// [0, 0.5). The floor must hold for every beta in [(1-u) beta, beta] and phi in
    /// [(1-u) phi, phi] (depth grows as both shrink, so the low corner is the worst
    /// case), so a plant within that box never violates it, in feed-forward or feedback.
    /// Default 0: the nominal model only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robust: Option<f64>,
    /// Uncertainty u in [0, 0.5) under which the plan's *first* cut alone must respect
    /// the floor (0 = plain descending power). The biggest such cut goes first, ahead of
    /// bigger ones; if none qualifies the biggest cut is lowered until it does; if none can
    /// be, the round offers no cuts. Feedback executes only that cut before re-planning, so
    /// a plant within the box never violates; feed-forward executes every cut anyway.
    /// Default ([`crate::planner::policy`]): the paper's 5 % mismatch in feedback and
    /// sessions, 0 in feed-forward.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lead_robust: Option<f64>,
    /// Largest number of beam-point pairs the planner may hold (default 2e7); a problem
    /// whose beam covers more is refused at validation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_pairs: Option<usize>,
}

impl NlpParams {
    /// Checks the parameters; field names carry no `planner.` prefix (the caller adds it).
    pub fn validate(&self, problem: &Problem) -> Result<(), ValidationError> {
        let mut errors = Vec::new();
        let mut bad = |f: &str, m: String| {
            errors.push(FieldError {
                field: f.into(),
                message: m,
            })
        };
        if self.max_iter == Some(0) {
            bad("max_iter", "must be >= 1".into());
        }
        if let Some(s) = self.starts {
            if !(1..=START_COUNT).contains(&s) {
                bad("starts", format!("must be 1..={START_COUNT}, got {s}"));
            }
        }
        if let Some(t) = self.tol {
            if !t.is_finite() || t < 0.0 {
                bad("tol", format!("must be a finite number >= 0, got {t}"));
            }
        }
        if let Some(f) = self.pseudo_constraint {
            if !f.is_finite() || !(0.0..=1.0).contains(&f) {
                bad("pseudo_constraint", format!("must lie in [0, 1], got {f}"));
            }
        }
        let lead = widest_lead_robust(self.lead_robust);
        check_uncertainty("lead_robust", lead, &mut bad);
        let robust = self.robust.unwrap_or(0.0);
        check_uncertainty("robust", robust, &mut bad);
        let ok = |v: f64| if (0.0..0.5).contains(&v) { v } else { 0.0 };
        let u = ok(robust).max(ok(lead));
        let max = self.max_pairs.unwrap_or(DEFAULT_MAX_PAIRS);
        if max == 0 {
            bad("max_pairs", "must be >= 1".into());
        } else {
            let est = estimated_pairs(problem, u);
            if est > max as f64 {
                bad(
                    "max_pairs",
                    format!(
                        "the beam (crater radius {:.3} mm at max_power) covers about {est:.3e} \
                         beam-point pairs on this grid, more than max_pairs = {max}",
                        cut_radius(problem, u)
                    ),
                );
            }
        }
        if errors.is_empty() {
            Ok(())
        } else {
            Err(ValidationError { errors })
        }
    }
}

/// Radius beyond which no cut of this problem removes anything, for the threshold
/// (1 - u) phi. With phi = 0 the support is unbounded in exact arithmetic; there it is
/// where g underflows to exactly 0.
pub(crate) fn cut_radius(problem: &Problem, u: f64) -> f64 {
    let l = &problem.laser;
    let phi = problem.tissue.phi * (1.0 - u);
    let r = crater_radius(l.max_power * l.dt, phi, l.w, l.order);
    if r.is_finite() {
        r
    } else {
        support_radius(l.w, l.order)
    }
}

/// Upper estimate of the number of beam-point pairs (box count on the mean spacing).
pub(crate) fn estimated_pairs(problem: &Problem, u: f64) -> f64 {
    let r = cut_radius(problem, u);
    let per_axis = |a: &[f64]| -> f64 {
        let n = a.len();
        if n < 2 {
            return 1.0;
        }
        let h = (a[n - 1] - a[0]) / (n - 1) as f64;
        (2.0 * r / h + 1.0).min(n as f64)
    };
    let mut k = per_axis(&problem.grid.x);
    if let Some(y) = &problem.grid.y {
        k *= per_axis(y);
    }
    k * problem.len() as f64
}

impl PlannerParams for NlpParams {
    fn kind(&self) -> &'static str {
        "nonlinear-opt"
    }

    fn horizon(&self) -> Horizon {
        Horizon::with_defaults(self.lambda, self.eps_c, self.max_cuts, self.max_rounds)
    }

    fn validate(&self, problem: &Problem) -> Result<(), ValidationError> {
        NlpParams::validate(self, problem)
    }
}

/// What one round runs with: every parameter resolved, the lead box decided by the caller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    pub lambda: f64,
    pub max_iter: usize,
    pub tol: f64,
    pub starts: usize,
    /// Pseudo-constraint f in [0, 1].
    pub pseudo: f64,
    /// Robust box of the whole plan.
    pub robust: f64,
    /// Lead box of the first cut.
    pub lead_robust: f64,
}

impl Settings {
    /// `params.lambda` and `params.lead_robust` are not read: `lambda` and `lead_robust`
    /// are the values decided for this job.
    pub fn new(params: &NlpParams, lambda: f64, lead_robust: f64) -> Self {
        Settings {
            lambda,
            max_iter: params.max_iter.unwrap_or(DEFAULT_MAX_ITER).max(1),
            tol: params.tol.unwrap_or(DEFAULT_TOL),
            starts: params
                .starts
                .unwrap_or(DEFAULT_STARTS)
                .clamp(1, START_COUNT),
            pseudo: params.pseudo_constraint.unwrap_or(0.0).clamp(0.0, 1.0),
            robust: params.robust.unwrap_or(0.0).clamp(0.0, MAX_UNCERTAINTY),
            lead_robust: lead_robust.clamp(0.0, MAX_UNCERTAINTY),
        }
    }

    /// The widest box any model of the round uses: the sparse pairs must reach as far as
    /// its crater.
    pub fn reach_uncertainty(&self) -> f64 {
        self.robust.max(self.lead_robust)
    }
}
