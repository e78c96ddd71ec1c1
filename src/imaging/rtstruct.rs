//! DICOM RT Structure Sets read into a label oracle (docs/model.md 7).
//!
//! An ROI is a set of CLOSED_PLANAR contours in patient coordinates (POINT and OPEN_PLANAR
//! ones are skipped). Contours are grouped into planes (same normal, same offset); on each
//! plane the ROI is the even-odd interior of all the plane's contours, so a contour inside
//! another makes a hole; that interior is extruded +-s/2 along the normal, with s the
//! plane's ContourSlabThickness or else the median gap between the ROI's planes; the ROI is
//! the union of its slabs. The selected ROIs' contours and the target's planes are kept for
//! the RTSTRUCT export; the patient and study attributes it copies are read apart
//! ([`super::source`]) and never reach a message.

use dicom_dictionary_std::tags;
use dicom_object::InMemDicomObject;
use nalgebra::{Vector2, Vector3};
use serde::Serialize;

use super::columns::{Anatomy, Region};
use super::contours::{median_gap, Plane, Stack};
use super::error::ImagingError;
use super::options::{LabelRef, Labels};
use crate::model::source::{SourcePlanes, SourceRoi, SourceRole};

/// Contours whose offsets along the normal differ by less than this share a plane, mm.
const PLANE_TOL: f64 = 1e-3;
/// Largest distance of a contour point from its contour's plane, mm.
const PLANARITY_TOL: f64 = 0.1;
/// (3006,0044) Contour Slab Thickness: retired from the standard, still written by some
/// planning systems, and the thickness docs/model.md 7 takes first.
const CONTOUR_SLAB_THICKNESS: dicom_core::Tag = dicom_core::Tag(0x3006, 0x0044);
/// Slab thickness of a lone plane with no ContourSlabThickness, mm.
const LONE_PLANE_SLAB: f64 = 1.0;

/// An ROI as the import report lists it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RoiInfo {
    pub number: i64,
    pub name: String,
    pub planes: usize,
    /// Slab thickness of its planes (the largest, when they differ), mm.
    pub slab_thickness: f64,
    /// Volume: the even-odd area of each plane times its slab thickness, mm^3.
    pub volume: f64,
}

#[derive(Debug, Clone)]
struct Roi {
    info: RoiInfo,
    stacks: Vec<Stack>,
}

/// What the import report says about a structure set.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RtstructInfo {
    pub target: Vec<RoiInfo>,
    pub avoid: Vec<RoiInfo>,
}

/// The selected ROIs of a structure set, ready to answer column queries.
pub struct StructureSet {
    target: Vec<Roi>,
    avoid: Vec<Roi>,
    pub info: RtstructInfo,
    pub warnings: Vec<String>,
    /// Sum of the target ROIs' volumes, mm^3.
    pub target_volume: f64,
    /// The thickest slab of any selected ROI, mm.
    pub coarsest_slab: f64,
    /// The selected ROIs' contours as the file gave them, for the RTSTRUCT export.
    pub source_rois: Vec<SourceRoi>,
    /// The target's contour planes (those of its stack with the most planes).
    pub planes: SourcePlanes,
}

/// One ROI's raw contours, before they are grouped.
struct RawRoi {
    number: i64,
    name: String,
    /// (points, ContourSlabThickness)
    closed: Vec<(Vec<Vector3<f64>>, Option<f64>)>,
    points: usize,
    open: usize,
}

fn corrupt_field(what: &str) -> ImagingError {
    ImagingError::corrupt(format!("RT Structure Set: {what}"))
}

/// Reads a structure set and selects the target and avoid ROIs.
pub fn read(
    obj: &InMemDicomObject,
    target: &Labels,
    avoid: &Labels,
) -> Result<StructureSet, ImagingError> {
    let rois = raw_rois(obj)?;
    if rois.iter().all(|r| r.closed.is_empty()) {
        return Err(ImagingError::invalid(
            "file",
            "the RT Structure Set holds no CLOSED_PLANAR contours (POINT and OPEN_PLANAR contours are ignored)",
        ));
    }
    let mut warnings = Vec::new();
    let mut pick = |labels: &Labels, field: &str| -> Result<Vec<Roi>, ImagingError> {
        let mut out: Vec<Roi> = Vec::new();
        for (i, l) in labels.0.iter().enumerate() {
            let r = find(&rois, l).ok_or_else(|| {
                ImagingError::invalid(
                    format!("{field}[{i}]"),
                    format!(
                        "no ROI {} in the file; it holds {}",
                        describe(l),
                        listing(&rois)
                    ),
                )
            })?;
            if out.iter().any(|o| o.info.number == r.number) {
                continue;
            }
            if r.closed.is_empty() {
                return Err(ImagingError::invalid(
                    format!("{field}[{i}]"),
                    format!(
                        "ROI {} {:?} has no CLOSED_PLANAR contours ({} POINT, {} OPEN_PLANAR ignored)",
                        r.number, r.name, r.points, r.open
                    ),
                ));
            }
            if r.points + r.open > 0 {
                warnings.push(format!(
                    "ROI {:?}: {} POINT and {} OPEN_PLANAR contours ignored",
                    r.name, r.points, r.open
                ));
            }
            out.push(build(r, &mut warnings)?);
        }
        Ok(out)
    };
    let target = pick(target, "target")?;
    let avoid = pick(avoid, "avoid")?;
    if let Some(r) = avoid
        .iter()
        .find(|a| target.iter().any(|t| t.info.number == a.info.number))
    {
        return Err(ImagingError::invalid(
            "avoid",
            format!(
                "ROI {:?} is also a target: a region cannot be both",
                r.info.name
            ),
        ));
    }
    let target_volume = target.iter().map(|r| r.info.volume).sum();
    let coarsest_slab = target
        .iter()
        .chain(&avoid)
        .map(|r| r.info.slab_thickness)
        .fold(0.0, f64::max);
    let source_rois = target
        .iter()
        .map(|r| (r, SourceRole::Target))
        .chain(avoid.iter().map(|r| (r, SourceRole::Avoid)))
        .filter_map(|(r, role)| {
            let raw = rois.iter().find(|x| x.number == r.info.number)?;
            Some(SourceRoi {
                number: raw.number,
                name: raw
                    .name
                    .chars()
                    .filter(|c| !c.is_control())
                    .take(64)
                    .collect(),
                role,
                contours: raw
                    .closed
                    .iter()
                    .map(|(pts, _)| pts.iter().flat_map(|p| [p.x, p.y, p.z]).collect())
                    .collect(),
            })
        })
        .collect();
    let planes = target_planes(&target);
    Ok(StructureSet {
        source_rois,
        planes,
        info: RtstructInfo {
            target: target.iter().map(|r| r.info.clone()).collect(),
            avoid: avoid.iter().map(|r| r.info.clone()).collect(),
        },
        target,
        avoid,
        warnings,
        target_volume,
        coarsest_slab,
    })
}

/// The planes of the target's stack with the most planes, with every target plane parallel
/// to them (a structure set whose target holds only degenerate contours falls back to
/// axial planes through the origin).
fn target_planes(target: &[Roi]) -> SourcePlanes {
    let stacks = || target.iter().flat_map(|r| &r.stacks);
    let Some(main) = stacks().max_by_key(|s| s.planes.len()) else {
        return SourcePlanes {
            normal: [0.0, 0.0, 1.0],
            offsets: vec![0.0],
        };
    };
    let mut offsets: Vec<f64> = stacks()
        .filter(|s| s.n.dot(&main.n) > 1.0 - 1e-4)
        .flat_map(|s| s.planes.iter().map(|p| p.d))
        .collect();
    offsets.sort_by(f64::total_cmp);
    offsets.dedup_by(|a, b| (*a - *b).abs() <= PLANE_TOL);
    SourcePlanes {
        normal: [main.n.x, main.n.y, main.n.z],
        offsets,
    }
}

/// One ROI of a structure set as an inspection lists it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RoiSummary {
    pub number: i64,
    pub name: String,
    /// CLOSED_PLANAR contours: only an ROI with some can be a target or avoid region.
    pub closed_contours: usize,
    /// POINT and OPEN_PLANAR contours (ignored by an import).
    pub ignored_contours: usize,
}

/// Every ROI of the structure set, so a client can offer them before it imports.
pub fn rois(obj: &InMemDicomObject) -> Result<Vec<RoiSummary>, ImagingError> {
    Ok(raw_rois(obj)?
        .into_iter()
        .map(|r| RoiSummary {
            number: r.number,
            name: r.name,
            closed_contours: r.closed.len(),
            ignored_contours: r.points + r.open,
        })
        .collect())
}

fn describe(l: &LabelRef) -> String {
    match l {
        LabelRef::Number(n) => format!("number {n}"),
        LabelRef::Name(s) => format!("named {s:?}"),
    }
}

fn listing(rois: &[RawRoi]) -> String {
    if rois.is_empty() {
        return "none".into();
    }
    rois.iter()
        .map(|r| format!("{} {:?}", r.number, r.name))
        .collect::<Vec<_>>()
        .join(", ")
}

/// An ROI by number, by exact name, by name ignoring case, or by a name that is a number.
fn find<'a>(rois: &'a [RawRoi], l: &LabelRef) -> Option<&'a RawRoi> {
    match l {
        LabelRef::Number(n) => rois.iter().find(|r| r.number == *n),
        LabelRef::Name(s) => {
            let s = s.trim();
            rois.iter()
                .find(|r| r.name == s)
                .or_else(|| {
                    let m: Vec<_> = rois
                        .iter()
                        .filter(|r| r.name.eq_ignore_ascii_case(s))
                        .collect();
                    (m.len() == 1).then(|| m[0])
                })
                .or_else(|| {
                    let n: i64 = s.parse().ok()?;
                    rois.iter().find(|r| r.number == n)
                })
        }
    }
}

fn seq(o: &InMemDicomObject, tag: dicom_core::Tag) -> &[InMemDicomObject] {
    o.get(tag).and_then(|e| e.items()).unwrap_or(&[])
}

/// The ROI names and contours of the file; nothing else is read from it.
fn raw_rois(obj: &InMemDicomObject) -> Result<Vec<RawRoi>, ImagingError> {
    let set = seq(obj, tags::STRUCTURE_SET_ROI_SEQUENCE);
    let contours = seq(obj, tags::ROI_CONTOUR_SEQUENCE);
    if set.is_empty() && contours.is_empty() {
        let modality = obj
            .get(tags::MODALITY)
            .and_then(|e| e.to_str().ok())
            .map(|s| s.trim().to_string())
            .unwrap_or_default();
        return Err(ImagingError::unsupported(if modality.is_empty() {
            "a DICOM file that is not an RT Structure Set (no Structure Set ROI Sequence)"
                .to_string()
        } else {
            format!("a DICOM {modality} file, not an RT Structure Set (RTSTRUCT)")
        }));
    }
    let mut rois: Vec<RawRoi> = Vec::new();
    for item in set {
        let number = item
            .get(tags::ROI_NUMBER)
            .and_then(|e| e.to_int::<i64>().ok())
            .ok_or_else(|| corrupt_field("an ROI without a readable ROI Number"))?;
        let name = item
            .get(tags::ROI_NAME)
            .and_then(|e| e.to_str().ok())
            .map(|s| s.trim().to_string())
            .unwrap_or_default();
        rois.push(RawRoi {
            number,
            name,
            closed: Vec::new(),
            points: 0,
            open: 0,
        });
    }
    for rc in contours {
        let number = rc
            .get(tags::REFERENCED_ROI_NUMBER)
            .and_then(|e| e.to_int::<i64>().ok())
            .ok_or_else(|| corrupt_field("an ROI Contour without a Referenced ROI Number"))?;
        let idx = match rois.iter().position(|r| r.number == number) {
            Some(i) => i,
            None => {
                rois.push(RawRoi {
                    number,
                    name: format!("ROI {number}"),
                    closed: Vec::new(),
                    points: 0,
                    open: 0,
                });
                rois.len() - 1
            }
        };
        for (ci, c) in seq(rc, tags::CONTOUR_SEQUENCE).iter().enumerate() {
            let kind = c
                .get(tags::CONTOUR_GEOMETRIC_TYPE)
                .and_then(|e| e.to_str().ok())
                .map(|s| s.trim().to_ascii_uppercase())
                .unwrap_or_default();
            let r = &mut rois[idx];
            match kind.as_str() {
                "CLOSED_PLANAR" => {}
                "POINT" => {
                    r.points += 1;
                    continue;
                }
                _ => {
                    r.open += 1;
                    continue;
                }
            }
            let what = || format!("ROI {number} contour {ci}");
            let data = c
                .get(tags::CONTOUR_DATA)
                .and_then(|e| e.to_multi_float64().ok())
                .ok_or_else(|| {
                    corrupt_field(&format!(
                        "{}: Contour Data is not a list of numbers",
                        what()
                    ))
                })?;
            if data.len() % 3 != 0 || data.len() < 9 {
                return Err(corrupt_field(&format!(
                    "{}: Contour Data needs x, y, z triples for at least 3 points, got {} numbers",
                    what(),
                    data.len()
                )));
            }
            if data.iter().any(|v| !v.is_finite() || v.abs() > 1e6) {
                return Err(corrupt_field(&format!(
                    "{}: Contour Data holds a non-finite or huge coordinate",
                    what()
                )));
            }
            let slab = c
                .get(CONTOUR_SLAB_THICKNESS)
                .and_then(|e| e.to_float64().ok())
                .filter(|s| s.is_finite() && *s > 0.0 && *s < 1e4);
            let pts = data
                .chunks_exact(3)
                .map(|p| Vector3::new(p[0], p[1], p[2]))
                .collect();
            r.closed.push((pts, slab));
        }
    }
    Ok(rois)
}

/// Newell's normal of a polygon, signed so that its largest component is positive.
fn normal(p: &[Vector3<f64>]) -> Option<Vector3<f64>> {
    let mut n = Vector3::zeros();
    for i in 0..p.len() {
        let (a, b) = (p[i], p[(i + 1) % p.len()]);
        n += Vector3::new(
            (a.y - b.y) * (a.z + b.z),
            (a.z - b.z) * (a.x + b.x),
            (a.x - b.x) * (a.y + b.y),
        );
    }
    let len = n.norm();
    if len.is_nan() || len <= 1e-9 {
        return None;
    }
    n /= len;
    let big = n.iamax();
    Some(if n[big] < 0.0 { -n } else { n })
}

/// A contour in its stack's plane: offset along the normal, in-plane points, slab thickness.
type Flat = (f64, Vec<Vector2<f64>>, Option<f64>);

/// Groups an ROI's contours into stacks of planes and fixes each plane's slab thickness.
fn build(r: &RawRoi, warnings: &mut Vec<String>) -> Result<Roi, ImagingError> {
    let mut stacks: Vec<(Stack, Vec<Flat>)> = Vec::new();
    let mut degenerate = 0;
    for (ci, (pts, slab)) in r.closed.iter().enumerate() {
        let Some(n) = normal(pts) else {
            degenerate += 1;
            continue;
        };
        let si = match stacks.iter().position(|(s, _)| s.n.dot(&n) > 1.0 - 1e-4) {
            Some(i) => i,
            None => {
                stacks.push((Stack::new(n), Vec::new()));
                stacks.len() - 1
            }
        };
        let st = &stacks[si].0;
        let offs: Vec<f64> = pts.iter().map(|p| st.n.dot(p)).collect();
        let d = offs.iter().sum::<f64>() / offs.len() as f64;
        let off_plane = offs.iter().map(|o| (o - d).abs()).fold(0.0, f64::max);
        if off_plane > PLANARITY_TOL {
            return Err(corrupt_field(&format!(
                "ROI {} {:?} contour {ci} is not planar (points {off_plane:.3} mm off its plane)",
                r.number, r.name
            )));
        }
        let flat = pts
            .iter()
            .map(|p| Vector2::new(st.e1.dot(p), st.e2.dot(p)))
            .collect();
        stacks[si].1.push((d, flat, *slab));
    }
    if degenerate > 0 {
        warnings.push(format!(
            "ROI {:?}: {degenerate} degenerate contour(s) (no area) ignored",
            r.name
        ));
    }
    let mut out = Vec::new();
    let (mut volume, mut thickest, mut planes) = (0.0, 0.0f64, 0);
    for (mut st, mut cs) in stacks {
        cs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut groups: Vec<Vec<Flat>> = Vec::new();
        for c in cs {
            match groups.last_mut() {
                Some(g) if (c.0 - g[0].0).abs() <= PLANE_TOL => g.push(c),
                _ => groups.push(vec![c]),
            }
        }
        let ds: Vec<f64> = groups.iter().map(|g| g[0].0).collect();
        let median = median_gap(&ds);
        for g in groups {
            let given = g
                .iter()
                .filter_map(|c| c.2)
                .fold(None, |m: Option<f64>, s| Some(m.map_or(s, |m| m.max(s))));
            let s = match (given, median) {
                (Some(s), _) => s,
                (None, Some(m)) => m,
                (None, None) => {
                    warnings.push(format!(
                        "ROI {:?} has a single contour plane and no ContourSlabThickness: a {LONE_PLANE_SLAB} mm slab is assumed",
                        r.name
                    ));
                    LONE_PLANE_SLAB
                }
            };
            let contours: Vec<Vec<Vector2<f64>>> = g.into_iter().map(|c| c.1).collect();
            let pl = Plane::new(ds[st.planes.len()], s, contours);
            volume += pl.area() * s;
            thickest = thickest.max(s);
            planes += 1;
            st.planes.push(pl);
        }
        out.push(st);
    }
    Ok(Roi {
        info: RoiInfo {
            number: r.number,
            name: r.name.clone(),
            planes,
            slab_thickness: thickest,
            volume,
        },
        stacks: out,
    })
}

impl StructureSet {
    fn rois(&self, r: Region) -> &[Roi] {
        match r {
            Region::Target => &self.target,
            Region::Avoid => &self.avoid,
        }
    }
    fn span(&self, r: Region, o: &Vector3<f64>, w: &Vector3<f64>, t_lo: f64) -> Option<(f64, f64)> {
        self.rois(r)
            .iter()
            .flat_map(|roi| &roi.stacks)
            .filter_map(|s| s.span(o, w, t_lo))
            .reduce(|a, b| (a.0.min(b.0), a.1.max(b.1)))
    }
}

impl Anatomy for StructureSet {
    fn contains(&self, region: Region, p: &Vector3<f64>) -> bool {
        self.rois(region)
            .iter()
            .flat_map(|r| &r.stacks)
            .any(|s| s.contains(p))
    }

    fn extent(&self, region: Region, a: &Vector3<f64>) -> Option<(f64, f64)> {
        self.rois(region)
            .iter()
            .flat_map(|r| &r.stacks)
            .filter_map(|s| s.extent(a))
            .reduce(|x, y| (x.0.min(y.0), x.1.max(y.1)))
    }

    fn lowest(&self, region: Region, o: &Vector3<f64>, w: &Vector3<f64>, t_lo: f64) -> Option<f64> {
        self.span(region, o, w, t_lo).map(|s| s.0)
    }

    fn highest(
        &self,
        region: Region,
        o: &Vector3<f64>,
        w: &Vector3<f64>,
        t_lo: f64,
    ) -> Option<f64> {
        self.span(region, o, w, t_lo).map(|s| s.1)
    }

    fn has_avoid(&self) -> bool {
        !self.avoid.is_empty()
    }
}
