//! The graph search's request parameters, their validation, and the settings a round runs
//! with once every default is applied.

use serde::{Deserialize, Serialize};

use crate::model::problem::{FieldError, PowerLevels, ValidationError};
use crate::model::{Problem, Tissue};
use crate::planner::spec::{Horizon, PlannerParams};
use crate::planner::{check_uncertainty, hybrid};

pub const DEFAULT_K_F: usize = 100_000;
pub const DEFAULT_A: f64 = 6.0;
pub const DEFAULT_B: f64 = 0.5;
pub const DEFAULT_EPS_N: f64 = 1e-6;
pub const DEFAULT_EPS_L: f64 = 1e-8;
/// Plan against the objective as the floor by default (docs/model.md 5.4's pseudo-constraint, the
/// paper's own suggestion): the surgeon's resection boundary is not cut below, and the
/// 2-D plans come out several times better than at 0, which lets the search overcut down
/// to the floor. `0` restores the paper's Algorithm 1.
pub const DEFAULT_PSEUDO_CONSTRAINT: f64 = 1.0;
/// Largest tree accepted per round: a bound on a round's memory (every node holds the
/// points its cut moved).
pub const MAX_K_F: usize = 5_000_000;
/// Largest node-weight exponent `a` accepted.
const MAX_A: f64 = 64.0;
/// Largest `theta_max` accepted, rad (as the laser's own `max_angle`).
const MAX_THETA: f64 = 1.4;

/// Parameters of `{"kind": "graph-search", ...}`; every field optional (docs/model.md defaults).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphParams {
    /// Tree size per round (default 1e5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k_f: Option<usize>,
    /// Node weight exponent: (max C* - C*_i)^a + eps_n (default 6).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub a: Option<f64>,
    /// Power weight sharpness: exp(b (max E - |E_k - E_p|)) (default 0.5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub b: Option<f64>,
    /// Overcut weight of C* (default 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lambda: Option<f64>,
    /// Node weight floor (default 1e-6).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eps_n: Option<f64>,
    /// Position weight floor (default 1e-8).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eps_l: Option<f64>,
    /// Largest beam tilt sampled, rad (default: the laser's max_angle, 0.35).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub theta_max: Option<f64>,
    /// Override of the laser's power levels: a count or a list in W.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub power_levels: Option<PowerLevels>,
    /// Stop a round as soon as a node's C* is at or below this.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_cost: Option<f64>,
    /// Where the beam is aimed: through the sampled surface point (`surface`, default) or
    /// through that point's (x, y) on the z = 0 plane (`plane`, the paper's code).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aim: Option<Aim>,
    /// Pseudo-constraint (docs/model.md 5.4): plan against the floor raised this fraction of the
    /// way towards the objective, z_c + f (max(z_d, z_c) - z_c); 0 = the true floor,
    /// 1 (default) = never cut below the objective. The true floor is always enforced too.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pseudo_constraint: Option<f64>,
    /// The hybrid of docs/model.md 5.4 ([`crate::planner::hybrid`]): each round first lets the
    /// nonlinear planner debulk with vertical cuts, then the graph search finishes from the
    /// state it predicts, with angled ones; `none` is the paper's Algorithm 1 alone.
    /// Default ([`crate::planner::policy`]): `nonlinear-opt` where every planned cut runs
    /// (feed-forward), because the hybrid's plans are better and faster than the search
    /// alone (see README's measured table), falling back to `none` where the nonlinear
    /// planner would refuse the problem (max_pairs); `none` where only a plan's first cut
    /// runs (feedback and sessions), because there the search's first cut does more than
    /// the debulk's small safe one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub debulk: Option<Debulk>,
    /// Uncertainty u in [0, 0.5) under which the plan's *first* cut alone must respect the
    /// floor, as in the nonlinear planner: a child of the root is kept only if it violates
    /// nothing for every tissue with beta and phi in [(1-u) nominal, nominal] (the low
    /// corner cuts deepest). Feedback executes only that cut before re-planning, so a plant
    /// within the box never cuts into the floor. Default ([`crate::planner::policy`]): the
    /// paper's 5 % mismatch in feedback and sessions, 0 in feed-forward. Passed on to the
    /// debulk.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lead_robust: Option<f64>,
    /// Robust plans (docs/model.md 5.5): u in [0, 0.5) under which *every* cut of the plan
    /// must respect the floor: a child is kept only if the plan so far, simulated on the
    /// box's low corner ((1 - u) beta, (1 - u) phi, the deepest-cutting tissue), violates
    /// nothing. Feed-forward carries the low corner's state from round to round, so an
    /// open-loop plan is safe for a plant anywhere in the box. Default 0. Passed on to the
    /// debulk.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robust: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eps_c: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_cuts: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_rounds: Option<usize>,
    /// Not a request field: the lead box's low corner must keep the planning floor (the
    /// pseudo-constraint's), not only the true floor. Identifying feedback sets it
    /// (docs/model.md 5.5): its box shrinks as the estimate tightens, and a first cut that
    /// overcuts the objective for a tissue of the box would leave points below the planning
    /// floor, which no later cut may touch.
    #[serde(skip)]
    pub lead_on_planning_floor: bool,
}

/// Whether a graph-search round starts with a nonlinear-optimisation debulk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Debulk {
    /// The search alone (the paper's Algorithm 1).
    None,
    /// The nonlinear planner first, with this search's lambda and pseudo-constraint.
    NonlinearOpt,
}

/// How a sampled laser position becomes the cut's (x_L, y_L) on the z = 0 plane.
///
/// docs/model.md 5.2 picks "a laser position among that node's surface points". With `surface`
/// the beam is aimed at that point: x_L = x + z tan theta_x (and y likewise), so a tilted
/// beam still passes through the point it was chosen for, however deep it lies. With
/// `plane` the beam passes through (x, y, 0), as the paper's code and peer_graph.py do;
/// in a deep crater a tilted beam then lands |z| tan theta away from the chosen point.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Aim {
    #[default]
    Surface,
    Plane,
}

/// What one round runs with: every parameter resolved against the problem.
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    pub k_f: usize,
    pub a: f64,
    pub b: f64,
    pub lambda: f64,
    pub eps_n: f64,
    pub eps_l: f64,
    pub theta_max: f64,
    pub levels: Vec<f64>,
    pub target_cost: f64,
    pub pseudo: f64,
    pub aim_surface: bool,
    /// The root's children must be safe for this tissue too (the lead box's low corner).
    pub lead_tissue: Option<Tissue>,
    /// The pseudo-constraint the lead box's low corner must keep too (0: the true floor only).
    pub lead_pseudo: f64,
    /// Every child must keep the plan safe for this tissue (the robust box's low corner).
    pub robust_tissue: Option<Tissue>,
}

impl GraphParams {
    /// The settings of a round on `problem`, with the overcut weight `lambda` and the lead
    /// box `lead_robust` decided by the caller (`params.lead_robust` is not read).
    pub fn settings(&self, problem: &Problem, lambda: f64, lead_robust: f64) -> Settings {
        Settings {
            k_f: self.k_f.unwrap_or(DEFAULT_K_F),
            a: self.a.unwrap_or(DEFAULT_A),
            b: self.b.unwrap_or(DEFAULT_B),
            lambda,
            eps_n: self.eps_n.unwrap_or(DEFAULT_EPS_N),
            eps_l: self.eps_l.unwrap_or(DEFAULT_EPS_L),
            theta_max: self.theta_max.unwrap_or(problem.laser.max_angle),
            levels: resolve_levels(problem, &self.power_levels),
            target_cost: self.target_cost.unwrap_or(f64::NEG_INFINITY),
            pseudo: self.pseudo_constraint.unwrap_or(DEFAULT_PSEUDO_CONSTRAINT),
            aim_surface: self.aim.unwrap_or_default() == Aim::Surface,
            lead_tissue: (lead_robust > 0.0).then(|| problem.lead_tissue(lead_robust)),
            lead_pseudo: if self.lead_on_planning_floor {
                self.pseudo_constraint.unwrap_or(DEFAULT_PSEUDO_CONSTRAINT)
            } else {
                0.0
            },
            robust_tissue: self.robust().map(|u| problem.tissue.low_corner(u)),
        }
    }

    /// The robust box's u when the request sets one above 0.
    pub fn robust(&self) -> Option<f64> {
        self.robust.filter(|u| *u > 0.0)
    }

    /// What is wrong with the search's own parameters (the debulk is checked apart).
    fn errors(&self, problem: &Problem) -> Vec<FieldError> {
        let mut errors = Vec::new();
        let mut bad = |f: &str, m: String| {
            errors.push(FieldError {
                field: f.into(),
                message: m,
            })
        };
        if let Some(k) = self.k_f {
            if !(1..=MAX_K_F).contains(&k) {
                bad("k_f", format!("must lie in 1..={MAX_K_F}, got {k}"));
            }
        }
        let finite_at_least = |v: Option<f64>, lo: f64, strict: bool| match v {
            None => true,
            Some(x) => x.is_finite() && if strict { x > lo } else { x >= lo },
        };
        if !finite_at_least(self.a, 0.0, false) || self.a.is_some_and(|a| a > MAX_A) {
            bad(
                "a",
                format!("must lie in [0, 64], got {:?}", self.a.unwrap_or_default()),
            );
        }
        if !finite_at_least(self.b, 0.0, false) {
            bad(
                "b",
                format!(
                    "must be a finite number >= 0, got {}",
                    self.b.unwrap_or_default()
                ),
            );
        }
        if !finite_at_least(self.eps_n, 0.0, true) {
            bad(
                "eps_n",
                format!(
                    "must be a finite number > 0, got {}",
                    self.eps_n.unwrap_or_default()
                ),
            );
        }
        if !finite_at_least(self.eps_l, 0.0, true) {
            bad(
                "eps_l",
                format!(
                    "must be a finite number > 0, got {}",
                    self.eps_l.unwrap_or_default()
                ),
            );
        }
        if let Some(t) = self.theta_max {
            if !t.is_finite() || !(0.0..=MAX_THETA).contains(&t) {
                bad("theta_max", format!("must lie in [0, 1.4] rad, got {t}"));
            }
        }
        if let Some(f) = self.pseudo_constraint {
            if !f.is_finite() || !(0.0..=1.0).contains(&f) {
                bad("pseudo_constraint", format!("must lie in [0, 1], got {f}"));
            }
        }
        if let Some(u) = self.lead_robust {
            check_uncertainty("lead_robust", u, &mut bad);
        }
        if let Some(u) = self.robust {
            check_uncertainty("robust", u, &mut bad);
        }
        if let Some(t) = self.target_cost {
            if !t.is_finite() || t < 0.0 {
                bad(
                    "target_cost",
                    format!("must be a finite number >= 0, got {t}"),
                );
            }
        }
        if let Some(levels) = &self.power_levels {
            levels.check("power_levels", problem.laser.max_power, &mut bad);
        }
        errors
    }
}

impl PlannerParams for GraphParams {
    fn kind(&self) -> &'static str {
        "graph-search"
    }

    fn horizon(&self) -> Horizon {
        Horizon::with_defaults(self.lambda, self.eps_c, self.max_cuts, self.max_rounds)
    }

    /// Field names are relative (`k_f`); the caller prefixes `planner.`.
    fn validate(&self, problem: &Problem) -> Result<(), ValidationError> {
        let mut errors = self.errors(problem);
        errors.extend(hybrid::debulk_errors(self, problem));
        if errors.is_empty() {
            Ok(())
        } else {
            Err(ValidationError { errors })
        }
    }
}

/// Resolves a power-level override against the problem's laser.
pub fn resolve_levels(problem: &Problem, levels: &Option<PowerLevels>) -> Vec<f64> {
    match levels {
        None => problem.laser.power_levels.clone(),
        Some(l) => l.resolve(
            problem.tissue.phi,
            problem.laser.dt,
            problem.laser.max_power,
        ),
    }
}
