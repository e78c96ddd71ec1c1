//! Reading an observation into the belief: the prediction through the executed cuts, the
//! model check's innovations, the outlier gate, the estimator's update, and the fusion.

use super::{fired_on, Belief, Estimator, Observation};
use crate::control::model_check::{self, Innovations};
use crate::control::ValidJob;
use crate::model::Cut;

/// The belief after the executed `cuts` and the measurement `observed`, and the
/// innovations the model check records. Without identification, the measurement itself
/// (its innovations against the nominal model's prediction). With it: the prediction with
/// the estimate before the measurement gives the innovations, and the outlier gate refuses
/// isolated spikes ([`model_check::gate`]), which then count as missing; the estimator
/// learns from the cuts, and the belief is predicted with the new estimate and fused with
/// the measurement (a refused height keeps the prediction). One cut is learnt from and
/// predicted exactly; a batch observed once learns from the points it moved in a way
/// linear in theta ([`Estimator::observe_batch`]) and is predicted through every cut.
pub(super) fn update_belief(
    job: &ValidJob,
    before: &Belief,
    cuts: &[Cut],
    observed: &Observation,
) -> (Belief, Innovations) {
    let observed = match observed {
        Observation::Points(s) => s,
        // A height map is read as the visible surface, its innovations taken at the grid's
        // nodes ([`crate::control::reading`]).
        Observation::Heights(z) => {
            return crate::control::reading::read_heights(job, before, cuts, z, fired_on);
        }
    };
    let laser = &job.problem.laser;
    let Some(est) = &before.estimator else {
        let mut s = before.surface();
        s.apply_all(cuts, &job.problem.tissue, laser);
        let predicted = Belief::of(&s);
        let sensor = job.plant.as_ref().map_or(0.0, |p| p.noise_std);
        let sensor = sensor.max(crate::control::identify::MIN_NOISE_SD);
        let (sd, reached) = model_check::expected(
            before,
            &predicted,
            cuts,
            None,
            job.problem.tissue,
            laser,
            sensor,
        );
        let inn = model_check::innovations(&predicted, observed, &sd, &reached, &[]);
        return (Belief::of(observed), inn);
    };
    let predict = |est: &Estimator, laser: &crate::model::Laser| match cuts {
        [cut] => before.predict(cut, est, laser),
        _ => before.predict_batch(cuts, est, laser),
    };
    let shaped = est.laser(laser);
    let prior = predict(est, &shaped);
    let (sd, reached) = model_check::expected(
        before,
        &prior,
        cuts,
        Some(est),
        job.problem.tissue,
        &shaped,
        est.estimate().noise_sd,
    );
    let gated = model_check::gate(&prior, observed, &sd);
    let inn = model_check::innovations(&prior, observed, &sd, &reached, &gated);
    let mut seen = observed.clone();
    for (p, g) in seen.points.iter_mut().zip(&gated) {
        if *g {
            p.z = f64::NAN;
        }
    }
    let mut est = est.clone();
    let (fired_on, rel) = fired_on(&est, before);
    match cuts {
        [cut] => est.observe_cut(&fired_on, &seen, cut, laser, rel),
        _ => est.observe_batch(&fired_on, &seen, cuts, laser, rel),
    };
    est.remember(&seen);
    let sensor = est.estimate().noise_sd;
    let mut predicted = predict(&est, &est.laser(laser));
    predicted.estimator = Some(est);
    let mut filled = seen;
    for (i, p) in filled.points.iter_mut().enumerate() {
        if !p.z.is_finite() {
            p.z = predicted.surface.get(i).map_or(0.0, |q| q[2]);
        }
    }
    let mut out = predicted.fuse(&filled, sensor);
    for (i, g) in gated.iter().enumerate() {
        if *g && i < out.surface.len() && i < predicted.surface.len() {
            out.surface[i] = predicted.surface[i];
            if let (Some(v), Some(b)) = (out.var.get_mut(i), out.bias.get_mut(i)) {
                *v = predicted.var_at(i);
                *b = predicted.bias_at(i);
            }
        }
    }
    (out, inn)
}
