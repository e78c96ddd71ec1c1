//! NIfTI-1 label maps (`.nii`, `.nii.gz`) read from memory into a label oracle.
//!
//! Our own header parser rather than a NIfTI crate: a label map needs a small part of the
//! format, and every field an upload can lie about (sizes, offsets, codes, the affine) is
//! checked here before anything is allocated from it. The affine follows docs/model.md 7:
//! sform when `sform_code > 0`, else qform when `qform_code > 0`, else pixdim scaling; RAS
//! is turned into patient LPS by negating x and y. A voxel is the box of its spacing around
//! its centre; [`LabelMap`] walks columns through those boxes.

use std::io::Read;

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

use super::error::ImagingError;
use super::options::{LabelRef, Labels};
use super::voxels::{bounding_box, LabelMap, AVOID, TARGET};

/// Size of a NIfTI-1 header; the first four bytes hold it.
pub const HEADER_LEN: usize = 348;
const NIFTI2_HEADER_LEN: i32 = 540;

/// Whether these bytes start a gzip stream.
pub fn is_gzip(b: &[u8]) -> bool {
    b.len() >= 2 && b[0] == 0x1f && b[1] == 0x8b
}

/// Whether these bytes start a NIfTI header of either version, in either byte order.
pub fn looks_like_nifti(b: &[u8]) -> bool {
    if b.len() < 4 {
        return false;
    }
    let a = [b[0], b[1], b[2], b[3]];
    [i32::from_le_bytes(a), i32::from_be_bytes(a)]
        .iter()
        .any(|&n| n == HEADER_LEN as i32 || n == NIFTI2_HEADER_LEN)
}

/// The voxel types a label map may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum DataType {
    U8,
    I8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl DataType {
    fn from_code(code: i16) -> Result<Self, ImagingError> {
        Ok(match code {
            2 => DataType::U8,
            256 => DataType::I8,
            4 => DataType::I16,
            512 => DataType::U16,
            8 => DataType::I32,
            768 => DataType::U32,
            1024 => DataType::I64,
            1280 => DataType::U64,
            16 => DataType::F32,
            64 => DataType::F64,
            32 | 128 | 1536 | 1792 | 2048 | 2304 => {
                return Err(ImagingError::unsupported(format!(
                    "NIfTI datatype {code} (complex or RGB) cannot hold labels: use an integer or float label map"
                )))
            }
            _ => {
                return Err(ImagingError::corrupt(format!(
                    "unknown NIfTI datatype code {code}"
                )))
            }
        })
    }
    fn size(self) -> usize {
        match self {
            DataType::U8 | DataType::I8 => 1,
            DataType::I16 | DataType::U16 => 2,
            DataType::I32 | DataType::U32 | DataType::F32 => 4,
            DataType::I64 | DataType::U64 | DataType::F64 => 8,
        }
    }
}

/// The header fields a label map needs, checked.
#[derive(Debug, Clone)]
struct Header {
    big_endian: bool,
    dims: [usize; 3],
    /// Volumes beyond the first (4-D and higher images); only the first is read.
    extra_volumes: u64,
    datatype: DataType,
    vox_offset: usize,
    slope: f64,
    inter: f64,
    pixdim: [f64; 8],
    qform_code: i16,
    sform_code: i16,
    quatern: [f64; 3],
    qoffset: [f64; 3],
    srow: [[f64; 4]; 3],
    units: u8,
}

struct Fields<'a> {
    b: &'a [u8],
    be: bool,
}

impl Fields<'_> {
    fn a<const N: usize>(&self, at: usize) -> [u8; N] {
        let mut a = [0u8; N];
        a.copy_from_slice(&self.b[at..at + N]);
        a
    }
    fn i16(&self, at: usize) -> i16 {
        let a = self.a::<2>(at);
        if self.be {
            i16::from_be_bytes(a)
        } else {
            i16::from_le_bytes(a)
        }
    }
    fn f32(&self, at: usize) -> f64 {
        let a = self.a::<4>(at);
        f64::from(if self.be {
            f32::from_be_bytes(a)
        } else {
            f32::from_le_bytes(a)
        })
    }
}

impl Header {
    /// Parses the first 348 bytes; refuses NIfTI-2, ANALYZE and .hdr/.img pairs by name.
    fn parse(b: &[u8]) -> Result<Header, ImagingError> {
        if b.len() < 4 {
            return Err(ImagingError::corrupt("too short for a NIfTI-1 header"));
        }
        let a = [b[0], b[1], b[2], b[3]];
        let (le, be) = (i32::from_le_bytes(a), i32::from_be_bytes(a));
        if le == NIFTI2_HEADER_LEN || be == NIFTI2_HEADER_LEN {
            return Err(ImagingError::unsupported(
                "NIfTI-2 is not supported: convert the label map to NIfTI-1 (e.g. nibabel's Nifti1Image)",
            ));
        }
        let big_endian = match (le, be) {
            (348, _) => false,
            (_, 348) => true,
            _ => {
                return Err(ImagingError::unsupported(
                    "not a NIfTI-1 header (sizeof_hdr is not 348)",
                ))
            }
        };
        if b.len() < HEADER_LEN {
            return Err(ImagingError::corrupt(format!(
                "truncated NIfTI-1 header: {} of {HEADER_LEN} bytes",
                b.len()
            )));
        }
        match &b[344..348] {
            b"n+1\0" => {}
            b"ni1\0" => {
                return Err(ImagingError::unsupported(
                    "a NIfTI-1 .hdr/.img pair: send one .nii or .nii.gz file",
                ))
            }
            _ => {
                return Err(ImagingError::unsupported(
                    "no NIfTI-1 magic (\"n+1\"): an ANALYZE 7.5 header? Convert it to NIfTI-1",
                ))
            }
        }
        let f = Fields { b, be: big_endian };
        let dim: Vec<i16> = (0..8).map(|i| f.i16(40 + 2 * i)).collect();
        let nd = dim[0];
        if !(1..=7).contains(&nd) {
            return Err(ImagingError::corrupt(format!(
                "dim[0] must be 1..7, got {nd}"
            )));
        }
        let mut dims = [1usize; 3];
        let mut extra_volumes = 1u64;
        for i in 1..=nd as usize {
            if dim[i] < 1 {
                return Err(ImagingError::corrupt(format!(
                    "dim[{i}] must be >= 1, got {}",
                    dim[i]
                )));
            }
            if i <= 3 {
                dims[i - 1] = dim[i] as usize;
            } else {
                extra_volumes *= dim[i] as u64;
            }
        }
        let datatype = DataType::from_code(f.i16(70))?;
        let pixdim: [f64; 8] = std::array::from_fn(|i| f.f32(76 + 4 * i));
        let vox = f.f32(108);
        if !vox.is_finite() || vox < HEADER_LEN as f64 || vox > i32::MAX as f64 {
            return Err(ImagingError::corrupt(format!(
                "vox_offset must be a number >= {HEADER_LEN}, got {vox}"
            )));
        }
        let (mut slope, mut inter) = (f.f32(112), f.f32(116));
        if slope == 0.0 || !slope.is_finite() {
            slope = 1.0;
            inter = 0.0;
        }
        if !inter.is_finite() {
            inter = 0.0;
        }
        Ok(Header {
            big_endian,
            dims,
            extra_volumes: extra_volumes.saturating_sub(1),
            datatype,
            vox_offset: vox as usize,
            slope,
            inter,
            pixdim,
            qform_code: f.i16(252),
            sform_code: f.i16(254),
            quatern: std::array::from_fn(|i| f.f32(256 + 4 * i)),
            qoffset: std::array::from_fn(|i| f.f32(268 + 4 * i)),
            srow: std::array::from_fn(|r| std::array::from_fn(|c| f.f32(280 + 16 * r + 4 * c))),
            units: b[123] & 7,
        })
    }

    fn voxels(&self) -> u64 {
        self.dims.iter().map(|&d| d as u64).product()
    }

    /// Bytes from the file's start to the end of the first volume.
    fn needed(&self) -> u64 {
        self.vox_offset as u64 + self.voxels() * self.datatype.size() as u64
    }

    fn check_size(&self, limit: u64) -> Result<(), ImagingError> {
        let need = self.needed();
        if need > limit {
            return Err(ImagingError::too_large(
                "file",
                format!(
                    "the header's dimensions {} x {} x {} ({}-byte voxels) need {need} bytes, more than the {limit}-byte limit",
                    self.dims[0],
                    self.dims[1],
                    self.dims[2],
                    self.datatype.size()
                ),
            ));
        }
        Ok(())
    }

    /// The sform rows as an affine (3x3, offset), in RAS.
    fn sform(&self) -> (Matrix3<f64>, Vector3<f64>) {
        let s = &self.srow;
        (
            Matrix3::new(
                s[0][0], s[0][1], s[0][2], s[1][0], s[1][1], s[1][2], s[2][0], s[2][1], s[2][2],
            ),
            Vector3::new(s[0][3], s[1][3], s[2][3]),
        )
    }

    /// The qform (quaternion, pixdim, qfac) as an affine, in RAS.
    fn qform(&self) -> Result<(Matrix3<f64>, Vector3<f64>), ImagingError> {
        let [b, c, d] = self.quatern;
        let a2 = 1.0 - (b * b + c * c + d * d);
        if a2 < -1e-6 || !a2.is_finite() {
            return Err(ImagingError::corrupt(
                "the qform quaternion (quatern_b, c, d) is longer than 1",
            ));
        }
        let a = a2.max(0.0).sqrt();
        let r = Matrix3::new(
            a * a + b * b - c * c - d * d,
            2.0 * (b * c - a * d),
            2.0 * (b * d + a * c),
            2.0 * (b * c + a * d),
            a * a + c * c - b * b - d * d,
            2.0 * (c * d - a * b),
            2.0 * (b * d - a * c),
            2.0 * (c * d + a * b),
            a * a + d * d - c * c - b * b,
        );
        let qfac = if self.pixdim[0] < 0.0 { -1.0 } else { 1.0 };
        let z = self.zooms()?;
        let m = r * Matrix3::from_diagonal(&Vector3::new(z[0], z[1], z[2] * qfac));
        Ok((m, Vector3::from(self.qoffset)))
    }

    fn zooms(&self) -> Result<[f64; 3], ImagingError> {
        let z = [self.pixdim[1], self.pixdim[2], self.pixdim[3]];
        if z.iter().any(|v| !v.is_finite() || *v <= 0.0) {
            return Err(ImagingError::corrupt(format!(
                "pixdim[1..3] must be positive voxel sizes, got {z:?}"
            )));
        }
        Ok(z)
    }
}

/// Which affine a label map was placed with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AffineSource {
    Sform,
    Qform,
    Pixdim,
}

/// What the import report says about a NIfTI image.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NiftiInfo {
    pub dims: [usize; 3],
    /// Voxel edge lengths along i, j, k, mm.
    pub spacing: [f64; 3],
    pub affine: AffineSource,
}

/// Decompresses (when gzip) and reads a label map, refusing anything over the size limit from
/// its header alone.
pub fn read(
    bytes: &[u8],
    target: &Labels,
    avoid: &Labels,
    limit: u64,
) -> Result<LabelMap, ImagingError> {
    let (header, data) = load(bytes, limit)?;
    let end = header.needed() as usize;
    build(&header, &data[header.vox_offset..end], target, avoid)
}

/// The header and the whole file (inflated when gzip), within the size limit.
fn load(bytes: &[u8], limit: u64) -> Result<(Header, std::borrow::Cow<'_, [u8]>), ImagingError> {
    if is_gzip(bytes) {
        let (h, all) = gunzip(bytes, limit)?;
        return Ok((h, std::borrow::Cow::Owned(all)));
    }
    let h = Header::parse(bytes)?;
    h.check_size(limit)?;
    if (bytes.len() as u64) < h.needed() {
        return Err(ImagingError::corrupt(format!(
            "truncated: the header needs {} bytes of header and voxels, the file has {}",
            h.needed(),
            bytes.len()
        )));
    }
    Ok((h, std::borrow::Cow::Borrowed(bytes)))
}

fn gz_error(e: std::io::Error) -> ImagingError {
    if e.kind() == std::io::ErrorKind::UnexpectedEof {
        ImagingError::corrupt("truncated gzip stream")
    } else {
        ImagingError::corrupt(format!("corrupt gzip stream: {e}"))
    }
}

/// Inflates the header first, checks the size it claims, then inflates only that much, and
/// reads on (within the limit) so that the stream's checksum is verified.
fn gunzip(bytes: &[u8], limit: u64) -> Result<(Header, Vec<u8>), ImagingError> {
    let mut d = flate2::read::MultiGzDecoder::new(bytes);
    let mut out = Vec::new();
    (&mut d)
        .take(HEADER_LEN as u64)
        .read_to_end(&mut out)
        .map_err(gz_error)?;
    if !looks_like_nifti(&out) {
        return Err(ImagingError::unsupported(
            "a gzip file that holds no NIfTI-1 header: only .nii.gz label maps may be compressed",
        ));
    }
    let h = Header::parse(&out)?;
    h.check_size(limit)?;
    let need = h.needed();
    (&mut d)
        .take(need - out.len() as u64)
        .read_to_end(&mut out)
        .map_err(gz_error)?;
    if (out.len() as u64) < need {
        return Err(ImagingError::corrupt(format!(
            "truncated: the header needs {need} bytes of header and voxels, the gzip stream holds {}",
            out.len()
        )));
    }
    std::io::copy(&mut (&mut d).take(limit - need), &mut std::io::sink()).map_err(gz_error)?;
    Ok((h, out))
}

/// Calls `f` with every voxel's value, in file order.
fn each_value(h: &Header, data: &[u8], mut f: impl FnMut(f64)) {
    macro_rules! run {
        ($t:ty) => {{
            const N: usize = std::mem::size_of::<$t>();
            for c in data.chunks_exact(N) {
                let mut a = [0u8; N];
                a.copy_from_slice(c);
                let v = if h.big_endian {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                };
                f(v as f64);
            }
        }};
    }
    match h.datatype {
        DataType::U8 => data.iter().for_each(|&v| f(f64::from(v))),
        DataType::I8 => run!(i8),
        DataType::I16 => run!(i16),
        DataType::U16 => run!(u16),
        DataType::I32 => run!(i32),
        DataType::U32 => run!(u32),
        DataType::I64 => run!(i64),
        DataType::U64 => run!(u64),
        DataType::F32 => run!(f32),
        DataType::F64 => run!(f64),
    }
}

/// NIfTI labels are integers: ROI names cannot select them.
fn integer_labels(l: &Labels, field: &str) -> Result<Vec<i64>, ImagingError> {
    l.0.iter()
        .enumerate()
        .map(|(i, r)| match r {
            LabelRef::Number(n) => Ok(*n),
            LabelRef::Name(s) => s.trim().parse::<i64>().map_err(|_| {
                ImagingError::invalid(
                    format!("{field}[{i}]"),
                    format!("a NIfTI label map has integer labels, not names: got {s:?}"),
                )
            }),
        })
        .collect()
}

fn build(
    h: &Header,
    data: &[u8],
    target: &Labels,
    avoid: &Labels,
) -> Result<LabelMap, ImagingError> {
    let want_t = integer_labels(target, "target")?;
    let want_a = integer_labels(avoid, "avoid")?;
    let mut warnings = Vec::new();
    let (source, (a_ras, b_ras)) = if h.sform_code > 0 {
        (AffineSource::Sform, h.sform())
    } else if h.qform_code > 0 {
        (AffineSource::Qform, h.qform()?)
    } else {
        let z = h.zooms()?;
        (
            AffineSource::Pixdim,
            (Matrix3::from_diagonal(&Vector3::from(z)), Vector3::zeros()),
        )
    };
    if a_ras.iter().chain(b_ras.iter()).any(|v| !v.is_finite()) {
        return Err(ImagingError::corrupt("the affine holds non-finite numbers"));
    }
    let scale = match h.units {
        1 => 1000.0,
        3 => 0.001,
        _ => 1.0,
    };
    if scale != 1.0 {
        warnings.push(format!(
            "the header's spatial unit is not mm: coordinates scaled by {scale} to mm"
        ));
    }
    if h.sform_code > 0 && h.qform_code > 0 {
        if let Ok((qa, qb)) = h.qform() {
            let gap = corner_gap(&h.dims, (&a_ras, &b_ras), (&qa, &qb)) * scale;
            if gap > 0.01 {
                warnings.push(format!(
                    "qform and sform disagree (by up to {gap:.3} mm at the image corners): the sform is used"
                ));
            }
        }
    }
    if h.extra_volumes > 0 {
        warnings.push(format!(
            "a {}-volume image: only the first volume is read",
            h.extra_volumes + 1
        ));
    }
    let flip = Matrix3::from_diagonal(&Vector3::new(-scale, -scale, scale));
    let m = flip * a_ras;
    let b = flip * b_ras;
    let m_inv = match m.try_inverse() {
        Some(i) if m.determinant().abs() > 1e-12 && i.iter().all(|v| v.is_finite()) => i,
        _ => return Err(ImagingError::corrupt("the affine is singular")),
    };

    // Each voxel becomes two bits; label maps hold long runs of one value, so the value of
    // the previous voxel is remembered.
    let (slope, inter) = (h.slope, h.inter);
    let mut seen_t = vec![false; want_t.len()];
    let mut seen_a = vec![false; want_a.len()];
    let mut fractional = false;
    let mut mask = Vec::with_capacity(h.voxels() as usize);
    let mut last = (f64::NAN.to_bits(), 0u8);
    each_value(h, data, |raw| {
        if raw.to_bits() != last.0 {
            let v = raw * slope + inter;
            let mut bits = 0u8;
            if v.is_finite() {
                let l = v.round();
                fractional |= (v - l).abs() > 1e-3;
                for (i, w) in want_t.iter().enumerate() {
                    if *w as f64 == l {
                        bits |= TARGET;
                        seen_t[i] = true;
                    }
                }
                for (i, w) in want_a.iter().enumerate() {
                    if *w as f64 == l {
                        bits |= AVOID;
                        seen_a[i] = true;
                    }
                }
            }
            last = (raw.to_bits(), bits);
        }
        mask.push(last.1);
    });
    if fractional {
        warnings.push("some voxel values are not integers after scl_slope: rounded".into());
    }
    for (field, want, seen) in [("target", &want_t, &seen_t), ("avoid", &want_a, &seen_a)] {
        if let Some(i) = seen.iter().position(|s| !s) {
            return Err(ImagingError::invalid(
                format!("{field}[{i}]"),
                format!(
                    "label {} is not in the image; it holds {}",
                    want[i],
                    present_labels(h, data)
                ),
            ));
        }
    }
    let spacing: [f64; 3] = std::array::from_fn(|c| m.column(c).norm());
    let bbox = [
        bounding_box(&mask, h.dims, TARGET),
        bounding_box(&mask, h.dims, AVOID),
    ];
    if let Some(bb) = &bbox[0] {
        let touches = (0..3).any(|a| bb[a][0] == 0 || bb[a][1] + 1 == h.dims[a]);
        if touches {
            warnings.push(
                "the target touches the image border: it may be cut off, continuing outside the image"
                    .into(),
            );
        }
    }
    let n_target = mask.iter().filter(|&&v| v & TARGET != 0).count();
    Ok(LabelMap {
        dims: h.dims,
        mask,
        m,
        b,
        m_inv,
        bbox,
        info: NiftiInfo {
            dims: h.dims,
            spacing,
            affine: source,
        },
        warnings,
        target_volume: n_target as f64 * m.determinant().abs(),
    })
}

/// The largest distance between where two affines put the image's corners.
fn corner_gap(
    dims: &[usize; 3],
    a: (&Matrix3<f64>, &Vector3<f64>),
    b: (&Matrix3<f64>, &Vector3<f64>),
) -> f64 {
    let mut gap: f64 = 0.0;
    for c in 0..8 {
        let ijk = Vector3::from_fn(|i, _| {
            if c >> i & 1 == 1 {
                dims[i] as f64 - 1.0
            } else {
                0.0
            }
        });
        gap = gap.max(((a.0 * ijk + a.1) - (b.0 * ijk + b.1)).norm());
    }
    gap
}

/// Voxels per label value (after the scaling), background 0 included.
fn label_counts(h: &Header, data: &[u8]) -> std::collections::BTreeMap<i64, u64> {
    let mut counts = std::collections::BTreeMap::<i64, u64>::new();
    let mut last = (f64::NAN.to_bits(), None::<i64>);
    each_value(h, data, |raw| {
        if raw.to_bits() != last.0 {
            let v = raw * h.slope + h.inter;
            let l = (v.is_finite() && v.abs() < 9e15).then(|| v.round() as i64);
            last = (raw.to_bits(), l);
        }
        if let Some(l) = last.1 {
            *counts.entry(l).or_default() += 1;
        }
    });
    counts
}

/// One label of a label map and its size, for a client choosing target and avoid.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LabelCount {
    pub label: i64,
    pub voxels: u64,
}

/// The labels a label map holds, as an inspection reports them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NiftiLabels {
    pub dims: [usize; 3],
    /// Every non-zero label, ascending.
    pub labels: Vec<LabelCount>,
}

/// The non-zero labels of a label map with their voxel counts (under the same size limit
/// as an import), so a client can offer them before it imports.
pub fn labels(bytes: &[u8], limit: u64) -> Result<NiftiLabels, ImagingError> {
    let (header, data) = load(bytes, limit)?;
    let end = header.needed() as usize;
    let labels = label_counts(&header, &data[header.vox_offset..end])
        .into_iter()
        .filter(|(l, _)| *l != 0)
        .map(|(label, voxels)| LabelCount { label, voxels })
        .collect();
    Ok(NiftiLabels {
        dims: header.dims,
        labels,
    })
}

/// The labels present, for an error that lists them.
fn present_labels(h: &Header, data: &[u8]) -> String {
    let counts = label_counts(h, data);
    let listed: Vec<String> = counts
        .iter()
        .filter(|(l, _)| **l != 0)
        .take(50)
        .map(|(l, n)| format!("{l} ({n} voxels)"))
        .collect();
    match listed.len() {
        0 => "no label but the background 0".into(),
        n if n == 50 && counts.len() > 51 => format!("{}, ...", listed.join(", ")),
        _ => listed.join(", "),
    }
}
