//! The request's `planner` object: `{"kind": "graph-search" | "nonlinear-opt", ...}`, the
//! receding-horizon settings every kind shares, and validation. Turning a spec into a
//! planner is [`super::policy::resolve`]'s job.

use serde::{Deserialize, Deserializer, Serialize};
use serde_json::{Map, Value};

use super::graph::GraphParams;
use super::nonlinear::NlpParams;
use crate::metrics::DEFAULT_LAMBDA;
use crate::model::problem::ValidationError;
use crate::model::{FieldError, Problem};

pub const DEFAULT_EPS_C: f64 = 1e-3;
pub const DEFAULT_MAX_CUTS: usize = 10_000;
pub const DEFAULT_MAX_ROUNDS: usize = 500;

/// The planner of a job: `{"kind": "graph-search" | "nonlinear-opt", ...parameters}`;
/// `kind` left out is [`DEFAULT_KIND`].
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum PlannerSpec {
    GraphSearch(GraphParams),
    NonlinearOpt(NlpParams),
}

/// The planner a request that names no `kind` gets.
pub const DEFAULT_KIND: &str = "graph-search";
/// The kinds a request may name.
pub const KINDS: &[&str] = &["graph-search", "nonlinear-opt"];

/// By hand rather than derived: serde's internally tagged enums require the tag, and the
/// documented default is a planner object without one. The parameter types refuse unknown
/// members themselves.
impl<'de> Deserialize<'de> for PlannerSpec {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let mut m = Map::<String, Value>::deserialize(d)?;
        let kind = match m.remove("kind") {
            None => DEFAULT_KIND.to_string(),
            Some(Value::String(k)) => k,
            Some(other) => {
                return Err(D::Error::invalid_type(
                    unexpected(&other),
                    &"a planner kind (\"graph-search\" or \"nonlinear-opt\")",
                ))
            }
        };
        let rest = Value::Object(m);
        match kind.as_str() {
            "graph-search" => GraphParams::deserialize(rest)
                .map(PlannerSpec::GraphSearch)
                .map_err(D::Error::custom),
            "nonlinear-opt" => NlpParams::deserialize(rest)
                .map(PlannerSpec::NonlinearOpt)
                .map_err(D::Error::custom),
            other => Err(D::Error::unknown_variant(other, KINDS)),
        }
    }
}

/// How a JSON value is described in a type error.
fn unexpected(v: &Value) -> serde::de::Unexpected<'_> {
    use serde::de::Unexpected;
    match v {
        Value::Null => Unexpected::Unit,
        Value::Bool(b) => Unexpected::Bool(*b),
        Value::Number(n) => n
            .as_f64()
            .map_or(Unexpected::Other("number"), Unexpected::Float),
        Value::String(s) => Unexpected::Str(s),
        Value::Array(_) => Unexpected::Seq,
        Value::Object(_) => Unexpected::Map,
    }
}

impl Default for PlannerSpec {
    fn default() -> Self {
        PlannerSpec::GraphSearch(GraphParams::default())
    }
}

/// Receding-horizon settings common to every planner, resolved.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Horizon {
    /// Overcut weight of C*.
    pub lambda: f64,
    /// Stop once a round improves C* by less than eps_c * (initial C*).
    pub eps_c: f64,
    /// Cut budget of the whole plan.
    pub max_cuts: usize,
    /// Round budget of the whole plan.
    pub max_rounds: usize,
}

impl Horizon {
    /// The settings as a request gives them, each missing one at its default.
    pub fn with_defaults(
        lambda: Option<f64>,
        eps_c: Option<f64>,
        max_cuts: Option<usize>,
        max_rounds: Option<usize>,
    ) -> Horizon {
        Horizon {
            lambda: lambda.unwrap_or(DEFAULT_LAMBDA),
            eps_c: eps_c.unwrap_or(DEFAULT_EPS_C),
            max_cuts: max_cuts.unwrap_or(DEFAULT_MAX_CUTS),
            max_rounds: max_rounds.unwrap_or(DEFAULT_MAX_ROUNDS),
        }
    }
}

/// What a spec needs of every planner's parameters, so that it matches on its kind once.
pub trait PlannerParams {
    /// The `kind` tag the request names the planner by.
    fn kind(&self) -> &'static str;
    /// The receding-horizon settings, defaults applied.
    fn horizon(&self) -> Horizon;
    /// Checks the planner's own parameters against `problem`; field names are relative
    /// (`k_f`), the spec prefixes `planner.`.
    fn validate(&self, problem: &Problem) -> Result<(), ValidationError>;
}

impl PlannerSpec {
    /// This planner with its lead box at least `u` wide: `u` where the request sets none (it
    /// replaces the mode default), the wider of the two where it does. Feedback with
    /// identification plans each cut safe for the estimate's credible box this way.
    pub fn with_lead_robust_at_least(&self, u: f64) -> PlannerSpec {
        let widen = |set: Option<f64>| Some(set.map_or(u, |v| v.max(u)));
        match self {
            PlannerSpec::GraphSearch(g) => PlannerSpec::GraphSearch(super::GraphParams {
                lead_robust: widen(g.lead_robust),
                ..g.clone()
            }),
            PlannerSpec::NonlinearOpt(n) => PlannerSpec::NonlinearOpt(super::NlpParams {
                lead_robust: widen(n.lead_robust),
                ..n.clone()
            }),
        }
    }

    /// The robust box of a plan (`robust`, either kind) when set above 0: every cut of a
    /// feed-forward plan keeps the floor for its low corner.
    pub fn robust(&self) -> Option<f64> {
        let u = match self {
            PlannerSpec::GraphSearch(g) => g.robust,
            PlannerSpec::NonlinearOpt(n) => n.robust,
        };
        u.filter(|u| *u > 0.0)
    }

    /// The parameters of whichever kind this is: the one match on the kind, besides
    /// [`super::policy::resolve`]'s.
    pub fn params(&self) -> &dyn PlannerParams {
        match self {
            PlannerSpec::GraphSearch(p) => p,
            PlannerSpec::NonlinearOpt(p) => p,
        }
    }

    pub fn kind(&self) -> &'static str {
        self.params().kind()
    }

    /// The horizon settings of either kind, with defaults.
    pub fn horizon(&self) -> Horizon {
        self.params().horizon()
    }

    /// Checks every parameter against `problem`; field names are prefixed `planner.`.
    pub fn validate(&self, problem: &Problem) -> Result<(), ValidationError> {
        let mut errors = horizon_errors(&self.horizon());
        if let Err(m) = self.params().validate(problem) {
            errors.extend(m.errors);
        }
        if errors.is_empty() {
            Ok(())
        } else {
            Err(ValidationError { errors }.prefixed("planner"))
        }
    }
}

fn horizon_errors(h: &Horizon) -> Vec<FieldError> {
    let mut errs = Vec::new();
    if !h.lambda.is_finite() || h.lambda < 1.0 {
        errs.push((
            "lambda",
            format!("must be a finite number >= 1, got {}", h.lambda),
        ));
    }
    if !h.eps_c.is_finite() || h.eps_c < 0.0 {
        errs.push((
            "eps_c",
            format!("must be a finite number >= 0, got {}", h.eps_c),
        ));
    }
    if h.max_cuts == 0 {
        errs.push(("max_cuts", "must be >= 1".to_string()));
    }
    if h.max_rounds == 0 {
        errs.push(("max_rounds", "must be >= 1".to_string()));
    }
    errs.into_iter()
        .map(|(f, m)| FieldError {
            field: f.into(),
            message: m,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::problem::from_value;
    use serde_json::json;

    #[test]
    fn planner_spec_parses_by_kind_and_refuses_unknown_fields() {
        let g: PlannerSpec = from_value(json!({"kind": "graph-search", "k_f": 10})).unwrap();
        assert!(matches!(
            g,
            PlannerSpec::GraphSearch(GraphParams { k_f: Some(10), .. })
        ));
        let n: PlannerSpec = from_value(json!({"kind": "nonlinear-opt", "max_cuts": 5})).unwrap();
        assert_eq!(n.horizon().max_cuts, 5);
        let e = from_value::<PlannerSpec>(json!({"kind": "graph-search", "kf": 10})).unwrap_err();
        assert!(e.to_string().contains("kf"), "{e}");
        assert!(from_value::<PlannerSpec>(json!({"kind": "magic"})).is_err());
        assert!(from_value::<PlannerSpec>(json!({"kind": 3})).is_err());
    }

    #[test]
    fn a_planner_without_kind_is_the_graph_search() {
        let g: PlannerSpec = from_value(json!({"k_f": 2000})).unwrap();
        assert!(matches!(
            g,
            PlannerSpec::GraphSearch(GraphParams {
                k_f: Some(2000),
                ..
            })
        ));
        assert_eq!(
            from_value::<PlannerSpec>(json!({})).unwrap(),
            PlannerSpec::default()
        );
        // Without kind the members are the graph search's: a nonlinear one is unknown.
        let e = from_value::<PlannerSpec>(json!({"max_iter": 5})).unwrap_err();
        assert!(e.to_string().contains("max_iter"), "{e}");
    }

    #[test]
    fn kind_is_the_serde_tag() {
        for spec in [
            PlannerSpec::default(),
            PlannerSpec::NonlinearOpt(NlpParams::default()),
        ] {
            let v = serde_json::to_value(&spec).unwrap();
            assert_eq!(v["kind"], json!(spec.kind()));
        }
    }
}
