//! One expansion of Algorithm 1: draw a cut for a node (position, tilt, power), simulate it
//! on the points it can reach, and return the child unless it violates the floor.

use nalgebra::Point3;
use rand::Rng;

use super::overlay::{Mark, Scratch, View};
use super::params::Settings;
use super::root::Root;
use super::sampling::{ideal_power, PowerSampler};
use super::stream::Stream;
use super::tree::{Child, Entry, Tree, CHECKPOINT_BUDGET, CHECKPOINT_EVERY};
use crate::metrics::point_cost;
use crate::model::beam::CutKernel;
use crate::model::kernel::crater_radius;
use crate::model::problem::VIOLATION_TOL;
use crate::model::{Cut, Problem, Tissue};

/// Added to every candidate radius, mm, so that rounding never drops a point on the edge
/// of a crater.
const EDGE_MARGIN: f64 = 1e-9;

/// The power levels a round draws from, and each level's crater radius (a pure function
/// of the level, so computed once per round rather than once per cut).
pub(super) struct Levels {
    pub power: PowerSampler,
    radius: Vec<f64>,
}

impl Levels {
    pub fn new(problem: &Problem, power: PowerSampler) -> Self {
        let (t, l) = (&problem.tissue, &problem.laser);
        let radius = power
            .levels()
            .iter()
            .map(|&e| crater_radius(e * l.dt, t.phi, l.w, l.order))
            .collect();
        Levels { power, radius }
    }
}

/// Samples one cut for the node `parent`, whose overlay is in `sc`, and simulates it.
/// Every random draw comes from `rng`, in a fixed order.
pub(super) fn expand(
    tree: &Tree,
    root: &Root,
    prm: &Settings,
    lv: &Levels,
    sc: &mut Scratch,
    parent: u32,
    rng: &mut Stream,
) -> Option<Child> {
    let p = root.problem;
    // With the tilts' tangents, once: the aim, the kernel's direction and the swath use them.
    let (cut, tans, level, aimed) = draw_cut(tree, root, prm, &lv.power, sc, rng);
    let k = CutKernel::with_radius(&cut, tans, lv.radius[level], &p.tissue, &p.laser);
    if k.radius <= 0.0 {
        return None;
    }
    // The point the beam was aimed at is the one the cut moves deepest (on the axis with
    // `aim: surface`), and in late rounds most cuts overcut it: tested first, the same
    // test the walk makes, so the outcome is the walk's and the walk is skipped.
    if let Some(np) = k.displaced(&aimed) {
        let (zc, zd) = root.heights(np.x, np.y);
        if below_floor(np.z, zc, zd, prm.pseudo) {
            return None;
        }
    }
    let swath = Swath::new(&cut, tans, root.z_max, tree.z_min);
    if let (0, Some(lo)) = (parent, &prm.lead_tissue) {
        if !safe_alone(root, &cut, tans, lo, &swath, prm.lead_pseudo) {
            return None;
        }
    }
    let reach = k.radius * swath.stretch + tree.drift + EDGE_MARGIN;
    let delta = simulate(tree, root, prm, sc, &k, &swath, reach, aimed.z)?;
    if let Some(lo) = &prm.robust_tissue {
        if !shadow_safe(p, &sc.shadow, &cut, tans, lo) {
            return None;
        }
    }
    let pn = &tree.nodes[parent as usize];
    Some(Child::new(
        root,
        tree,
        parent,
        cut,
        pn.cost + delta,
        sc.moved.clone(),
        checkpoint(tree, sc, pn.depth + 1),
        sc.child_sums(tree, root, prm.eps_l),
    ))
}

/// `t.tan()`, without the call for the untilted axis (every 2-D cut's y): tan(+-0) = +-0.
#[inline]
fn tan(t: f64) -> f64 {
    if t == 0.0 {
        t
    } else {
        t.tan()
    }
}

/// The cut: a position among the node's points, a tilt uniform in [-theta_max,
/// theta_max] (two in 3-D), a power level weighted around the ideal power there, aimed
/// as `aim` says; with its tilts' tangents, the index of its power level and the point.
fn draw_cut(
    tree: &Tree,
    root: &Root,
    prm: &Settings,
    power: &PowerSampler,
    sc: &mut Scratch,
    rng: &mut Stream,
) -> (Cut, (f64, f64), usize, Point3<f64>) {
    let p = root.problem;
    let three_d = p.is_3d();
    let (pos, e) = sc.sample_position(tree, root, prm.eps_l, rng);
    let th = prm.theta_max;
    let mut draw_angle = || {
        if th > 0.0 {
            rng.random_range(-th..=th)
        } else {
            0.0
        }
    };
    let theta_x = draw_angle();
    let theta_y = if three_d { draw_angle() } else { 0.0 };
    let ep = ideal_power(e, p.tissue.beta, p.tissue.phi, p.laser.dt);
    let level = power.sample_index(ep, rng.random::<f64>());
    let tans = (tan(theta_x), tan(theta_y));
    // Aim: the beam passes through the chosen point itself (x_L = x + z tan theta), or,
    // with aim = plane, through the point's (x, y) on the z = 0 plane as the paper writes it.
    let (ax, ay) = if prm.aim_surface {
        (pos.z * tans.0, if three_d { pos.z * tans.1 } else { 0.0 })
    } else {
        (0.0, 0.0)
    };
    let cut = Cut {
        x: pos.x + ax,
        y: if three_d { pos.y + ay } else { 0.0 },
        theta_x,
        theta_y,
        power: power.levels()[level],
    };
    (cut, tans, level, pos)
}

/// Whether a moved point at height `z` over (z_c, z_d) lies below the floor or the
/// planning floor of pseudo-constraint `pseudo`: as [`Problem::violates`], below by more
/// than the tolerance (never without a floor or a raised one).
#[inline(always)]
fn below_floor(z: f64, zc: f64, zd: f64, pseudo: f64) -> bool {
    z < zc - VIOLATION_TOL
        || (pseudo > 0.0 && z < Problem::floor_between(zc, zd, pseudo) - VIOLATION_TOL)
}

/// Where a cut's axis crosses the heights the tree's points span: the axis passes
/// L + (-z) (tan tx, tan ty) at height z, and a point within R of the axis lies within
/// R `stretch` of it horizontally, stretch = sqrt(1 + tan^2 tx + tan^2 ty).
struct Swath {
    xs: (f64, f64),
    ys: (f64, f64),
    stretch: f64,
    /// The tilts' tangents.
    tans: (f64, f64),
}

impl Swath {
    fn new(cut: &Cut, (tx, ty): (f64, f64), z_top: f64, z_bottom: f64) -> Self {
        let (za, zb) = (-z_top, -z_bottom);
        Swath {
            xs: (cut.x + za * tx, cut.x + zb * tx),
            ys: (cut.y + za * ty, cut.y + zb * ty),
            stretch: (1.0 + tx * tx + ty * ty).sqrt(),
            tans: (tx, ty),
        }
    }
}

/// Whether a first cut, fired alone on the root, respects the floor for the lead box's
/// low corner `lo` (a wider, deeper crater than nominal), and, when `pseudo` > 0, the
/// planning floor of that pseudo-constraint too.
fn safe_alone(
    root: &Root,
    cut: &Cut,
    tans: (f64, f64),
    lo: &Tissue,
    swath: &Swath,
    pseudo: f64,
) -> bool {
    let p = root.problem;
    let kl = CutKernel::with_tans(cut, tans, lo, &p.laser);
    let reach = kl.radius * swath.stretch + EDGE_MARGIN;
    let mut unsafe_ = false;
    root.index.around(swath.xs, swath.ys, reach, |i| {
        if !unsafe_ {
            if let Some(np) = kl.displaced(&root.pts[i as usize]) {
                let (zc, zd) = root.heights(np.x, np.y);
                unsafe_ = np.z < zc - VIOLATION_TOL
                    || (pseudo > 0.0
                        && np.z < Problem::floor_between(zc, zd, pseudo) - VIOLATION_TOL);
            }
        }
    });
    !unsafe_
}

/// Whether `cut`, fired on the low corner's state of the node (`shadow`), keeps every point
/// of it above the floor (robust rounds). The shadow's points drift from the root's bucket
/// grid, so every point is tried: the cost of a robust search.
fn shadow_safe(
    p: &Problem,
    shadow: &[nalgebra::Point3<f64>],
    cut: &Cut,
    tans: (f64, f64),
    lo: &Tissue,
) -> bool {
    let k = CutKernel::with_tans(cut, tans, lo, &p.laser);
    shadow.iter().all(|q| match k.displaced(q) {
        Some(np) => !p.violates(np.x, np.y, np.z),
        None => true,
    })
}

/// What a cut does to one point: nothing, a move (new position and error, and the old
/// error), or a move below the floor or the planning floor.
enum Probe {
    Stays,
    Moves(Entry, f64),
    Violates,
}

/// What the cut of kernel `k` (its axis through (cx, cy, 0) with tangents (tx, ty), and
/// R stretch squared `lim2`) does to point `i` of the node whose overlay is `view`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn probe_point(
    view: &View,
    root: &Root,
    k: &CutKernel,
    (cx, cy): (f64, f64),
    (tx, ty): (f64, f64),
    lim2: f64,
    pseudo: f64,
    i: u32,
) -> Probe {
    let iu = i as usize;
    let (q, e_old) = match view.get(iu) {
        Some(en) => (en.pos, en.e),
        None => (root.pts[iu], root.e[iu]),
    };
    let (hx, hy) = (q.x - (cx - q.z * tx), q.y - (cy - q.z * ty));
    if hx * hx + hy * hy > lim2 {
        return Probe::Stays;
    }
    match k.displaced(&q) {
        Some(np) => {
            let (zc, zd) = root.heights(np.x, np.y);
            if below_floor(np.z, zc, zd, pseudo) {
                Probe::Violates
            } else {
                let en = Entry {
                    pos: np,
                    e: np.z - zd,
                    idx: i,
                };
                Probe::Moves(en, e_old)
            }
        }
        None => Probe::Stays,
    }
}

/// Applies the cut to the node's points within `reach` of its swath, collecting the moved
/// ones in `sc.moved` (in the bucket grid's order) and returning the change of C*; None if
/// a moved point violates the floor or the planning floor, or nothing moves. `z_aim`, the
/// height of the point the cut was drawn for, says where the crater's deepest points lie.
#[allow(clippy::too_many_arguments)]
fn simulate(
    tree: &Tree,
    root: &Root,
    prm: &Settings,
    sc: &mut Scratch,
    k: &CutKernel,
    swath: &Swath,
    reach: f64,
    z_aim: f64,
) -> Option<f64> {
    sc.clear_moved();
    // A point whose horizontal offset h from the axis, at its own height, exceeds R
    // stretch is farther than R from the axis (distance >= |h| / stretch): it is skipped
    // before the exact distance, which would leave it in place too.
    let lim = k.radius * swath.stretch + EDGE_MARGIN;
    let lim2 = lim * lim;
    let (cx, cy) = (k.origin.x, k.origin.y);
    let (tx, ty) = swath.tans;
    let lambda = prm.lambda;
    let pseudo = prm.pseudo;
    let view = View::new(&sc.mark, sc.gen, sc.cp, tree);
    let (c, t) = ((cx, cy), (tx, ty));
    // One row of buckets (every 2-D grid): the points are tried from the axis outwards,
    // where the deepest moves (and so most violations) are, and kept in `sc.probed`; a cut
    // that violates is then dropped after a point or two rather than half its crater.
    let x_mid = cx - z_aim * tx;
    if let Some((cand, mid)) = root.index.row_around(swath.xs, swath.ys, reach, x_mid) {
        // Every slot is written before it is read: a cut that does not violate visits
        // them all.
        let probed = &mut sc.probed;
        if probed.len() < cand.len() {
            probed.resize(cand.len(), None);
        }
        let n = cand.len() as isize;
        let (mut lo, mut hi) = (mid as isize - 1, mid as isize);
        while lo >= 0 || hi < n {
            for j in [hi, lo] {
                if (0..n).contains(&j) {
                    match probe_point(&view, root, k, c, t, lim2, pseudo, cand[j as usize]) {
                        Probe::Violates => return None,
                        Probe::Moves(en, e_old) => probed[j as usize] = Some((en, e_old)),
                        Probe::Stays => probed[j as usize] = None,
                    }
                }
            }
            hi += 1;
            lo -= 1;
        }
        let kept = sc.probed[..cand.len()].iter().flatten().copied();
        return record(kept, &mut sc.moved, &mut sc.mmark, sc.mgen, lambda);
    }
    // Several rows (3-D): a bucket whose points cannot come within R stretch of the axis at
    // their own height (horizontally) holds no point the cut moves (its distance to the
    // axis is at least that offset / stretch): skipped before its points are looked up. The
    // swath box spans every height of the tree, a bucket's points only their own. The
    // buckets are walked from the one under the aimed point outwards, ring by ring: nine
    // in ten cuts that reach the walk violate, at a point near the axis, which the grid's
    // order (row by row from the box's edge) met after most of the candidates, and rows
    // from the aimed one outwards (each row from its edge) after several. The moves are
    // then put back in the grid's order, (bucket, point).
    let may = |b: usize| tree.may_reach(root, b, c, t, lim);
    let mid = (cx - z_aim * tx, cy - z_aim * ty);
    let kept_moves = &mut sc.kept;
    kept_moves.clear();
    let kept = root
        .index
        .around_buckets_from_while(swath.xs, swath.ys, reach, mid, may, |i| {
            match probe_point(&view, root, k, c, t, lim2, pseudo, i) {
                Probe::Violates => false,
                Probe::Moves(en, e_old) => {
                    kept_moves.push((en, e_old));
                    true
                }
                Probe::Stays => true,
            }
        });
    if !kept {
        return None;
    }
    kept_moves.sort_unstable_by_key(|(en, _)| (root.bucket[en.idx as usize], en.idx));
    let kept = sc.kept.iter().copied();
    record(kept, &mut sc.moved, &mut sc.mmark, sc.mgen, lambda)
}

/// Records a walk's moves (new entry, old error), given in the grid's order, as the cut's
/// moved points (`moved`, marked in `mmark` with generation `mgen`) and returns the change
/// of C* summed in that order; None if nothing moves.
fn record(
    kept: impl Iterator<Item = (Entry, f64)>,
    moved: &mut Vec<Entry>,
    mmark: &mut [Mark],
    mgen: u32,
    lambda: f64,
) -> Option<f64> {
    let mut delta = 0.0;
    for (en, e_old) in kept {
        delta += point_cost(en.e, lambda) - point_cost(e_old, lambda);
        mmark[en.idx as usize] = Mark {
            gen: mgen,
            slot: moved.len() as u32,
        };
        moved.push(en);
    }
    (!moved.is_empty()).then_some(delta)
}

/// The child's whole overlay, when its depth calls for a checkpoint and the round's budget
/// has room: the parent's overlay (in `sc`) with the cut's moves applied on top, in place,
/// and the points it moves first after it.
fn checkpoint(tree: &Tree, sc: &Scratch, depth: u32) -> Option<Vec<Entry>> {
    if !depth.is_multiple_of(CHECKPOINT_EVERY) || tree.checkpoint_entries >= CHECKPOINT_BUDGET {
        return None;
    }
    let mut all = Vec::with_capacity(sc.len_bound(tree) + sc.moved.len());
    for en in sc.overlay(tree) {
        let i = en.idx as usize;
        let m = sc.mmark[i];
        all.push(if m.gen == sc.mgen {
            sc.moved[m.slot as usize]
        } else {
            *en
        });
    }
    let view = sc.view(tree);
    for en in &sc.moved {
        if view.get(en.idx as usize).is_none() {
            all.push(*en);
        }
    }
    Some(all)
}
