//! Entry points for the criterion benchmarks (`benches/kernels.rs`): one trust-region QP
//! step of the nonlinear planner on a problem's initial surface. Not part of the API.

use super::params::{NlpParams, Settings};
use super::setup::{setup, Setup};
use super::subproblem::qp_step;
use crate::model::{Problem, Surface};

/// Fraction of the largest power the step's trust region spans (the solver's first radius).
const RADIUS: f64 = 0.25;

/// The sparse model of a round and a feasible iterate, ready for a QP step.
pub struct OneQpStep {
    s: Setup,
    e: Vec<f64>,
    dep: Vec<f64>,
    cdep: Vec<f64>,
}

impl OneQpStep {
    /// The model of `params` (overcut weight `lambda`, no lead box) at `state`, with every
    /// power at half the largest, repaired to feasibility.
    pub fn new(problem: &Problem, state: &Surface, params: &NlpParams, lambda: f64) -> Self {
        let cfg = Settings::new(params, lambda, 0.0);
        let s = setup(problem, state, &cfg);
        let (e, cdep) = s.feasible_start(vec![0.5 * s.emax; s.nvar()]);
        let dep = s.depth(&e);
        OneQpStep { s, e, dep, cdep }
    }

    /// Variables of the model (0: nothing to step).
    pub fn nvar(&self) -> usize {
        self.s.nvar()
    }

    /// One QP step (assembly and Clarabel's solve): the step's largest component, or None
    /// when the solver stalls.
    pub fn run(&self) -> Option<f64> {
        let step = qp_step(
            &self.s,
            &self.e,
            &self.dep,
            &self.cdep,
            RADIUS * self.s.emax,
        )
        .ok()?;
        Some(step.d.iter().fold(0.0, |m, v| m.max(v.abs())))
    }
}
