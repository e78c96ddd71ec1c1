//! One start of the trust-region sequential QP: park the off cuts, solve the sub-problem,
//! repair the step on the true model, accept or reject it by the actual / predicted
//! decrease, resize the region. Every iterate is feasible.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use super::setup::Setup;
use super::subproblem::{model_decrease, qp_step, Stall, Step};
use crate::planner::{Progress, Steering};

/// Trust-region radius at the start, as a fraction of E_max.
const INITIAL_RADIUS: f64 = 0.25;
/// A start ends once the radius falls below this fraction of E_max.
const MIN_RADIUS: f64 = 1e-7;
/// Factor a failed sub-problem or a poor step shrinks the radius by.
const SHRINK: f64 = 0.25;
/// Factor a good step that reached the region's edge grows the radius by (up to E_max).
const GROW: f64 = 2.0;
/// A step is accepted when it decreases the objective by at least this fraction of the
/// decrease the model predicted.
const ACCEPT_RATIO: f64 = 1e-3;
/// Below this ratio the region shrinks.
const POOR_RATIO: f64 = 0.25;
/// Above this ratio, with a step at least `EDGE` of the radius long, the region grows.
const GOOD_RATIO: f64 = 0.75;
const EDGE: f64 = 0.8;
/// Solver failures in a row retried with a smaller region.
const SOLVER_RETRIES: usize = 4;
/// A sub-problem step this short (W, largest component) counts as none.
const MIN_STEP: f64 = 1e-14;
/// Accepted steps below the tolerance, running, that end a start.
const STALLED_STEPS: usize = 3;
/// Parked cuts sit this far (relative) below their threshold, where they remove nothing.
const PARK_BELOW: f64 = 1e-12;
/// Floor of |D_d|^2, the scale of the tolerance (a state already at its target).
const MIN_REFERENCE: f64 = 1e-300;

/// What the starts share: iteration count and the best C* so far, for progress reports.
pub(super) struct Shared<'a> {
    pub steer: &'a Steering<'a>,
    done: Progress,
    iterations: AtomicU64,
    best: Mutex<(f64, usize)>,
}

impl<'a> Shared<'a> {
    /// Progress continues `done`; the best C* starts at the round's, `c_now`.
    pub fn new(steer: &'a Steering<'a>, done: Progress, c_now: f64) -> Self {
        Shared {
            steer,
            done,
            iterations: AtomicU64::new(0),
            best: Mutex::new((c_now, 0)),
        }
    }

    /// Iterations of every start so far.
    pub fn iterations(&self) -> u64 {
        self.iterations.load(Ordering::Relaxed)
    }

    fn report(&self, s: &Setup, dep: &[f64], e: &[f64]) {
        let it = self.iterations.fetch_add(1, Ordering::Relaxed) + 1;
        let c = s.cost(dep);
        let (best_cost, cuts) = {
            let mut b = self.best.lock().unwrap_or_else(|p| p.into_inner());
            if c < b.0 {
                *b = (c, s.active_cuts(e));
            }
            *b
        };
        (self.steer.progress)(&Progress {
            round: self.done.round,
            nodes_expanded: self.done.nodes_expanded + it,
            best_cost,
            cuts: self.done.cuts + cuts,
        });
    }
}

/// A feasible iterate: powers, nominal and constraint-model depths, objective.
struct Iterate {
    e: Vec<f64>,
    dep: Vec<f64>,
    cdep: Vec<f64>,
    f: f64,
}

/// A sub-problem's step as the true model sees it, once repaired.
struct Trial {
    next: Iterate,
    /// Actual decrease of the objective.
    actual: f64,
    /// Actual over predicted decrease (-1 when the model predicts none).
    ratio: f64,
    /// Largest component of the repaired step.
    stepnorm: f64,
}

/// The box trust region |E - E^k|_inf <= delta.
struct Region {
    delta: f64,
    min: f64,
    max: f64,
}

impl Region {
    /// Shrinks after a poor step (from the sub-problem's step length `dnorm`: a step the
    /// repair cancelled says nothing about a good radius), grows after a good one that
    /// reached the edge.
    fn update(&mut self, t: &Trial, dnorm: f64) {
        if t.ratio < POOR_RATIO {
            self.delta = SHRINK * self.delta.min(dnorm);
        } else if t.ratio > GOOD_RATIO && t.stepnorm > EDGE * self.delta {
            self.delta = (GROW * self.delta).min(self.max);
        }
    }

    fn collapsed(&self) -> bool {
        self.delta < self.min
    }
}

/// One start: trust-region SQP from `e0`. Returns the powers and |D - D_d|^2.
pub(super) fn solve_from(
    s: &Setup,
    e0: Vec<f64>,
    max_iter: usize,
    tol: f64,
    shared: &Shared,
) -> (Vec<f64>, f64) {
    let (e, cdep) = s.feasible_start(e0);
    let dep = s.depth(&e);
    let f = s.objective(&dep);
    let mut it = Iterate { e, dep, cdep, f };
    let f_ref: f64 = s.dd.iter().map(|v| v * v).sum::<f64>().max(MIN_REFERENCE);
    let mut region = Region {
        delta: INITIAL_RADIUS * s.emax,
        min: MIN_RADIUS * s.emax,
        max: s.emax,
    };
    let mut small = 0;
    let mut failures = 0;
    for _ in 0..max_iter {
        if shared.steer.cancelled() {
            break;
        }
        park(s, &mut it);
        let step = match qp_step(s, &it.e, &it.dep, &it.cdep, region.delta) {
            Ok(step) => {
                failures = 0;
                step
            }
            Err(Stall::Solver) if failures < SOLVER_RETRIES && region.delta > region.min => {
                failures += 1;
                region.delta *= SHRINK;
                shared.report(s, &it.dep, &it.e);
                continue;
            }
            Err(_) => {
                shared.report(s, &it.dep, &it.e);
                break;
            }
        };
        let dnorm = max_abs(&step.d);
        if dnorm <= MIN_STEP {
            shared.report(s, &it.dep, &it.e);
            break;
        }
        let t = trial(s, &it, &step);
        region.update(&t, dnorm);
        if t.actual > 0.0 && t.ratio > ACCEPT_RATIO {
            small = if t.actual < tol * f_ref { small + 1 } else { 0 };
            it = t.next;
        }
        shared.report(s, &it.dep, &it.e);
        if small >= STALLED_STEPS || region.collapsed() {
            break;
        }
    }
    (it.e, it.f)
}

/// Takes the sub-problem's step, clipped to the power bounds and repaired to feasibility,
/// and judges it on the true model.
fn trial(s: &Setup, it: &Iterate, step: &Step) -> Trial {
    let target: Vec<f64> = (0..s.nvar())
        .map(|k| (it.e[k] + step.d[k]).clamp(0.0, s.ub[k]))
        .collect();
    let (e_try, cdep_try) = s.repair(&it.e, target);
    let dep_try = s.depth(&e_try);
    let d_true: Vec<f64> = (0..s.nvar()).map(|k| e_try[k] - it.e[k]).collect();
    let f_try = s.objective(&dep_try);
    let pred = model_decrease(s, &it.dep, &step.slope, &d_true);
    let actual = it.f - f_try;
    Trial {
        next: Iterate {
            e: e_try,
            dep: dep_try,
            cdep: cdep_try,
            f: f_try,
        },
        actual,
        ratio: if pred > 0.0 { actual / pred } else { -1.0 },
        stepnorm: max_abs(&d_true),
    }
}

/// Parks the off cuts at points still above the objective at their threshold, so that the
/// model sees the slope of switching them on. That moves nothing nominally; a robust
/// constraint model (lower threshold) does see it, so there the parking is repaired like a
/// step.
fn park(s: &Setup, it: &mut Iterate) {
    let park = s.threshold() * (1.0 - PARK_BELOW);
    let unparked = it.e.clone();
    let mut parked = false;
    for (k, ek) in it.e.iter_mut().enumerate() {
        let j = s.loc[k];
        if *ek < park && it.dep[j] < s.dd[j] && park <= s.ub[k] {
            *ek = park;
            parked = true;
        }
    }
    if parked && s.constraint.phi < s.nominal.phi {
        let e = std::mem::take(&mut it.e);
        (it.e, it.cdep) = s.repair(&unparked, e);
    }
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |m, x| m.max(x.abs()))
}
