#!/usr/bin/env python3
"""Writes the imaging test fixtures of tests/imaging_*.rs (docs/model.md section 7).

    python3 -m pip install numpy nibabel pydicom
    python3 tests/data/imaging/make_fixtures.py [OUT_DIR]     # default: this script's folder

One analytic anatomy in patient LPS mm, written in several encodings:
- target: a sphere, centre C, radius R;
- vessel: a cylinder along patient x, just above part of the sphere (those columns' target is
  unreachable) and disjoint from it;
- ring: a vertical tube with a hole (outer and inner radius), away from the sphere.

Label maps (label 1 sphere, 2 vessel, 3 ring; a voxel takes the label whose region holds its
centre):
- ras_iso.nii.gz       RAS-aligned, 1 mm isotropic, uint8, sform and qform (also as .nii)
- lps_aniso.nii.gz     LPS-ordered (i -> left, j -> posterior), 0.8 x 0.9 x 1.5 mm, int16,
                       big endian, sform and qform
- oblique.nii.gz       rotated 0.9 mm voxels, float32 labels, sform only
- qform_only.nii.gz    rotated, k flipped (qfac -1), 1.1 x 1.1 x 1.3 mm, uint16, qform only
- nifti2.nii           a tiny NIfTI-2 image (refused)
RT Structure Sets (ROI 1 GTV sphere, 2 Vessel, 3 Ring, 4 Marker with a POINT; GTV also has an
OPEN_PLANAR contour that must be ignored; axial contours 1 mm apart; the vessel's contours
carry ContourSlabThickness 1.0, the others take the median plane gap):
- rtstruct.dcm         preamble and file meta, explicit VR little endian
- rtstruct_nometa.dcm  the same data set bare: no preamble, no meta, implicit VR
- rtstruct_points.dcm  only a POINT contour (refused: no closed contours)
The patient is "Doe^Jane" (ID PID-12345, born 19700101): tests check these never come out.

Expected maps, on the grids of two frames (one axis-aligned, one oblique):
- expected_axis.json, expected_oblique.json: {"options": {frame, grid, target, avoid},
  "zd": analytic z_d, "za": analytic z_avoid (null where the column misses the vessel),
  "rho": distance of each column from the sphere's centre, "anatomy": the constants}
- reference_FIXTURE_FRAME.json: shared/reference/imaging_reference.py's output for the same
  options, when that script is found (../shared/reference beside the checkout).
"""
import gzip
import json
import math
import os
import subprocess
import sys

import numpy as np
import nibabel as nib
import pydicom
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = sys.argv[1] if len(sys.argv) > 1 else HERE

C = np.array([10.0, -20.0, 30.0])    # sphere centre, LPS mm
R = 10.0
VESSEL_Y, VESSEL_Z, VESSEL_R = -11.5, 38.0, 1.5
VESSEL_X = (-10.0, 30.0)
RING_C = np.array([45.0, -20.0, 30.0])
RING_OUT, RING_IN = 6.0, 3.0
RING_Z = (24.0, 36.0)
ANATOMY = {
    "sphere": {"centre": C.tolist(), "radius": R},
    "vessel": {"point": [0.0, VESSEL_Y, VESSEL_Z], "direction": [1.0, 0.0, 0.0],
               "radius": VESSEL_R, "x": list(VESSEL_X)},
    "ring": {"centre": RING_C.tolist(), "outer": RING_OUT, "inner": RING_IN, "z": list(RING_Z)},
    "patient": {"name": "Doe^Jane", "id": "PID-12345", "birth_date": "19700101"},
}


def labels_at(p):
    """Label of patient points p (..., 3): 1 sphere, 2 vessel, 3 ring, else 0."""
    out = np.zeros(p.shape[:-1], np.int32)
    d = np.linalg.norm(p - C, axis=-1)
    vy, vz = p[..., 1] - VESSEL_Y, p[..., 2] - VESSEL_Z
    vessel = (vy ** 2 + vz ** 2 <= VESSEL_R ** 2) & (p[..., 0] >= VESSEL_X[0]) & (p[..., 0] <= VESSEL_X[1])
    rr = np.hypot(p[..., 0] - RING_C[0], p[..., 1] - RING_C[1])
    ring = (rr <= RING_OUT) & (rr >= RING_IN) & (p[..., 2] >= RING_Z[0]) & (p[..., 2] <= RING_Z[1])
    out[ring] = 3
    out[vessel] = 2
    out[d <= R] = 1
    return out


def rotation(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def label_map(m_ras, lo_lps, hi_lps):
    """A volume whose voxel centres RAS = m_ras @ ijk + b cover the LPS box [lo, hi]."""
    flip = np.diag([-1.0, -1.0, 1.0])
    m = flip @ m_ras                           # ijk -> LPS
    corners = np.array([[x, y, z] for x in (lo_lps[0], hi_lps[0]) for y in (lo_lps[1], hi_lps[1])
                        for z in (lo_lps[2], hi_lps[2])])
    # Choose the offset so that index space starts at 0 and covers every corner.
    inv = np.linalg.inv(m)
    ijk = corners @ inv.T
    start = np.floor(ijk.min(axis=0)) - 1
    dims = (np.ceil(ijk.max(axis=0)) - start + 2).astype(int)
    b_lps = m @ start
    ii, jj, kk = np.meshgrid(*[np.arange(n) for n in dims], indexing="ij")
    idx = np.stack([ii, jj, kk], axis=-1).astype(float)
    p = idx @ m.T + b_lps
    data = labels_at(p)
    aff = np.eye(4)
    aff[:3, :3] = m_ras
    aff[:3, 3] = flip @ b_lps
    return data, aff


def save_nifti(name, data, aff, dtype, sform, qform, endian="<", descrip=b"patient Doe^Jane"):
    hdr = nib.Nifti1Header(endianness=endian)
    img = nib.Nifti1Image(data.astype(dtype), aff, hdr)
    img.set_data_dtype(np.dtype(dtype).newbyteorder(endian))
    img.set_sform(aff, code=1 if sform else 0)
    img.set_qform(aff, code=1 if qform else 0)
    img.header["descrip"] = descrip
    img.header.set_xyzt_units("mm")
    path = os.path.join(OUT, name)
    nib.save(img, path)
    return path


def nifti_fixtures():
    lo = np.array([C[0] - R - 4, C[1] - R - 4, C[2] - R - 4])
    hi = np.array([RING_C[0] + RING_OUT + 3, C[1] + R + 4, C[2] + R + 4])
    out = {}
    data, aff = label_map(np.diag([1.0, 1.0, 1.0]), lo, hi)
    out["ras_iso.nii.gz"] = save_nifti("ras_iso.nii.gz", data, aff, np.uint8, True, True)
    save_nifti("ras_iso.nii", data, aff, np.uint8, True, True)
    data, aff = label_map(np.diag([-0.8, -0.9, 1.5]), lo, hi)
    out["lps_aniso.nii.gz"] = save_nifti("lps_aniso.nii.gz", data, aff, np.int16, True, True, endian=">")
    m = rotation([1.0, 2.0, 3.0], 0.45) @ np.diag([0.9, 0.9, 0.9])
    data, aff = label_map(m, lo, hi)
    out["oblique.nii.gz"] = save_nifti("oblique.nii.gz", data, aff, np.float32, True, False)
    m = rotation([0.0, 0.0, 1.0], 0.5) @ np.diag([1.1, 1.1, -1.3])
    data, aff = label_map(m, lo, hi)
    out["qform_only.nii.gz"] = save_nifti("qform_only.nii.gz", data, aff, np.uint16, False, True)
    tiny = nib.Nifti2Image(np.zeros((2, 2, 2), np.uint8), np.eye(4))
    nib.save(tiny, os.path.join(OUT, "nifti2.nii"))
    return out


def circle(centre, r, z, n=64):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a), np.full(n, z)], axis=1)


def contour(kind, pts, slab=None):
    c = Dataset()
    c.ContourGeometricType = kind
    c.NumberOfContourPoints = len(pts)
    c.ContourData = [f"{v:.4f}" for v in np.asarray(pts).ravel()]
    if slab is not None:
        c.add_new((0x3006, 0x0044), "DS", f"{slab}")
    return c


def structure_set(points_only=False):
    ds = Dataset()
    ds.SpecificCharacterSet = "ISO_IR 100"
    ds.SOPClassUID = "1.2.840.10008.5.1.4.1.1.481.3"
    ds.SOPInstanceUID = "1.2.826.0.1.3680043.8.498.1"
    ds.Modality = "RTSTRUCT"
    ds.PatientName = ANATOMY["patient"]["name"]
    ds.PatientID = ANATOMY["patient"]["id"]
    ds.PatientBirthDate = ANATOMY["patient"]["birth_date"]
    ds.StudyInstanceUID = "1.2.826.0.1.3680043.8.498.2"
    ds.SeriesInstanceUID = "1.2.826.0.1.3680043.8.498.3"
    ds.StructureSetLabel = "test"
    frame_uid = "1.2.826.0.1.3680043.8.498.4"
    rois = [(1, "GTV"), (2, "Vessel"), (3, "Ring"), (4, "Marker")]
    if points_only:
        rois = [(4, "Marker")]
    ds.StructureSetROISequence = Sequence()
    for n, name in rois:
        r = Dataset()
        r.ROINumber = n
        r.ROIName = name
        r.ReferencedFrameOfReferenceUID = frame_uid
        r.ROIGenerationAlgorithm = "MANUAL"
        ds.StructureSetROISequence.append(r)
    seqs = {}
    if not points_only:
        # Sphere: 20 axial planes 1 mm apart, each slab's circle taken at the slab centre.
        gtv = []
        for k in range(20):
            z = C[2] - R + 0.5 + k
            gtv.append(contour("CLOSED_PLANAR", circle(C, math.sqrt(R * R - (z - C[2]) ** 2), z)))
        # An open line across the sphere's middle: ignored (as CLOSED it would flip parity).
        gtv.append(contour("OPEN_PLANAR", [[C[0] - 5, C[1], C[2] + 0.5], [C[0] + 5, C[1], C[2] + 0.5]]))
        seqs[1] = gtv
        # Vessel: axial strips (rectangles) on 3 planes, explicit 1 mm slabs.
        ves = []
        for k in range(3):
            z = VESSEL_Z - VESSEL_R + 0.5 + k
            hw = math.sqrt(VESSEL_R ** 2 - (z - VESSEL_Z) ** 2)
            x0, x1 = VESSEL_X
            ves.append(contour("CLOSED_PLANAR", [[x0, VESSEL_Y - hw, z], [x1, VESSEL_Y - hw, z],
                                                 [x1, VESSEL_Y + hw, z], [x0, VESSEL_Y + hw, z]], slab=1.0))
        seqs[2] = ves
        # Ring: outer and inner circle on each plane (even-odd makes the hole).
        ring = []
        for k in range(int(RING_Z[1] - RING_Z[0])):
            z = RING_Z[0] + 0.5 + k
            ring.append(contour("CLOSED_PLANAR", circle(RING_C, RING_OUT, z)))
            ring.append(contour("CLOSED_PLANAR", circle(RING_C, RING_IN, z)[::-1]))
        seqs[3] = ring
    seqs[4] = [contour("POINT", [[C[0], C[1], C[2] + R + 5]])]
    ds.ROIContourSequence = Sequence()
    for n, _ in rois:
        rc = Dataset()
        rc.ReferencedROINumber = n
        rc.ROIDisplayColor = [255, 0, 0]
        rc.ContourSequence = Sequence(seqs[n])
        ds.ROIContourSequence.append(rc)
    return ds


def with_meta(ds):
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = ds.SOPClassUID
    meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = "1.2.826.0.1.3680043.8.498.5"
    ds.file_meta = meta
    ds.preamble = b"\0" * 128
    return ds


def rtstruct_fixtures():
    out = {}
    p = os.path.join(OUT, "rtstruct.dcm")
    with_meta(structure_set()).save_as(p, enforce_file_format=True)
    out["rtstruct.dcm"] = p
    p = os.path.join(OUT, "rtstruct_nometa.dcm")
    structure_set().save_as(p, implicit_vr=True, little_endian=True, enforce_file_format=False)
    out["rtstruct_nometa.dcm"] = p
    with_meta(structure_set(points_only=True)).save_as(os.path.join(OUT, "rtstruct_points.dcm"),
                                                       enforce_file_format=True)
    return out


def frames():
    axis = {"origin": [C[0], C[1], C[2] + R + 1.0], "u": [1.0, 0.0, 0.0], "v": [0.0, 1.0, 0.0]}
    rot = rotation([1.0, -0.5, 0.0], 0.35) @ rotation([0.0, 0.0, 1.0], 0.3)
    u, v = rot[:, 0], rot[:, 1]
    w = np.cross(u, v)
    oblique = {"origin": (C + w * (R + 1.0)).tolist(), "u": u.tolist(), "v": v.tolist()}
    g = [float(x) for x in np.arange(-12.0, 12.0001, 1.0)]
    return {"axis": (axis, g), "oblique": (oblique, g)}


def analytic(frame, grid):
    o, u, v = (np.asarray(frame[k]) for k in ("origin", "u", "v"))
    w = np.cross(u, v)
    zd, za, rho = [], [], []
    for y in grid:
        rzd, rza, rrho = [], [], []
        for x in grid:
            q = o + x * u + y * v - C
            b = q @ w
            disc = b * b - (q @ q - R * R)
            rzd.append(float(-b - math.sqrt(disc)) if disc > 0 else 0.0)
            rrho.append(float(np.linalg.norm(q - b * w)))
            # Vessel (infinite along x within its x range; columns here stay inside that range).
            a0 = o + x * u + y * v - np.array([0.0, VESSEL_Y, VESSEL_Z])
            dd = np.array([1.0, 0.0, 0.0])
            qp, wp = a0 - (a0 @ dd) * dd, w - (w @ dd) * dd
            A, B, Cc = wp @ wp, qp @ wp, qp @ qp - VESSEL_R ** 2
            disc = B * B - A * Cc
            top = None
            if A > 1e-12 and disc > 0:
                t1, t2 = (-B - math.sqrt(disc)) / A, (-B + math.sqrt(disc)) / A
                top = t2 if t2 <= 0 else (0.0 if t1 <= 0 else None)
            rza.append(None if top is None else float(top))
        zd.append(rzd)
        za.append(rza)
        rho.append(rrho)
    return zd, za, rho


def main():
    os.makedirs(OUT, exist_ok=True)
    fixtures = {**nifti_fixtures(), **rtstruct_fixtures()}
    ref = os.path.join(HERE, "..", "..", "..", "..", "shared", "reference", "imaging_reference.py")
    ref = os.environ.get("IMAGING_REFERENCE", ref)
    for fname, (frame, grid) in frames().items():
        zd, za, rho = analytic(frame, grid)
        opts = {"frame": frame, "grid": {"x": grid, "y": grid}}
        with open(os.path.join(OUT, f"expected_{fname}.json"), "w") as f:
            json.dump({"options": opts, "zd": zd, "za": za, "rho": rho, "anatomy": ANATOMY}, f)
        if not os.path.exists(ref):
            continue
        for name, path in fixtures.items():
            dicom = name.endswith(".dcm")
            o = dict(opts, target=["GTV"] if dicom else [1], avoid=["Vessel"] if dicom else [2])
            optpath = os.path.join(OUT, "_opts.json")
            with open(optpath, "w") as f:
                json.dump(o, f)
            res = subprocess.run([sys.executable, ref, optpath, path], check=True,
                                 capture_output=True, text=True)
            prob = json.loads(res.stdout)["problem"]
            base = name.split(".")[0]
            with open(os.path.join(OUT, f"reference_{base}_{fname}.json"), "w") as f:
                json.dump({"objective": np.round(prob["objective"], 4).tolist(),
                           "constraint": np.round(prob["constraint"], 4).tolist()}, f)
            os.remove(optpath)
    print("wrote", sorted(os.listdir(OUT)))


if __name__ == "__main__":
    main()
