#!/usr/bin/env python3
"""Reads an exported RTSTRUCT (pydicom) and SEG (highdicom) back and compares them with the
regions the job computed (docs/model.md 7.1). Run by tests/imaging_export_dicom.rs:

    python3 tests/dicom_readback.py EXPECTED.json RTSTRUCT.dcm SEG.dcm

EXPECTED.json: {"labels": {"planned removal": voxels, ...}, "voxel_volume": mm^3,
"dims": [nx, ny, nz], "frame_of_reference_uid": uid, "source_rois": [names],
"attributes": {keyword: value}}. Exits 0 and prints one JSON line of the volumes read
when everything agrees; exits 1 naming the first disagreement; exits 3 when pydicom or
highdicom is missing.
"""
import json
import sys

try:
    import numpy as np
    import pydicom
    import highdicom as hd
except ImportError as e:  # the caller decides whether a missing reader fails
    print(f"missing python module: {e}", file=sys.stderr)
    sys.exit(3)

TOLERANCE = 0.15


def fail(msg):
    print(msg, file=sys.stderr)
    sys.exit(1)


def plane_area(points, normal):
    """Signed area of a planar polygon about `normal` (Newell)."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    q = np.roll(p, -1, axis=0)
    return 0.5 * float(np.dot(np.cross(p, q).sum(axis=0), normal))


def rtstruct_volumes(path):
    ds = pydicom.dcmread(path)
    if ds.Modality != "RTSTRUCT" or ds.SOPClassUID != "1.2.840.10008.5.1.4.1.1.481.3":
        fail(f"{path}: not an RT Structure Set")
    names = {int(r.ROINumber): str(r.ROIName) for r in ds.StructureSetROISequence}
    out = {}
    for rc in ds.ROIContourSequence:
        name = names[int(rc.ReferencedROINumber)]
        contours = [c for c in getattr(rc, "ContourSequence", [])]
        if not contours:
            out[name] = 0.0
            continue
        first = np.asarray(contours[0].ContourData, dtype=float).reshape(-1, 3)
        # Newell's normal of the first contour, for the planes' orientation.
        q = np.roll(first, -1, axis=0)
        n = np.cross(first, q).sum(axis=0)
        n = n / np.linalg.norm(n)
        planes = {}
        for c in contours:
            if c.ContourGeometricType != "CLOSED_PLANAR":
                fail(f"{name}: a {c.ContourGeometricType} contour")
            pts = np.asarray(c.ContourData, dtype=float).reshape(-1, 3)
            if len(pts) != int(c.NumberOfContourPoints):
                fail(f"{name}: NumberOfContourPoints disagrees with ContourData")
            d = round(float(np.dot(pts.mean(axis=0), n)), 3)
            planes[d] = planes.get(d, 0.0) + plane_area(pts, n)
        offs = sorted(planes)
        gaps = sorted(b - a for a, b in zip(offs, offs[1:]))
        s = gaps[len(gaps) // 2] if gaps else 1.0
        out[name] = sum(abs(a) for a in planes.values()) * s
    return ds, out


def main():
    expected = json.load(open(sys.argv[1]))
    ds, volumes = rtstruct_volumes(sys.argv[2])
    if ds.FrameOfReferenceUID != expected["frame_of_reference_uid"]:
        fail("RTSTRUCT: FrameOfReferenceUID is not the source's")
    for kw, v in expected.get("attributes", {}).items():
        if str(ds.get(kw, "")) != v:
            fail(f"RTSTRUCT: {kw} was not copied from the source")
    for name in expected["source_rois"]:
        if name not in volumes or volumes[name] <= 0:
            fail(f"RTSTRUCT: the source ROI {name!r} is missing")
    vv = expected["voxel_volume"]
    report = {"rtstruct": {}, "seg": {}}
    for name, voxels in expected["labels"].items():
        want = voxels * vv
        got = volumes.get(name)
        if got is None:
            fail(f"RTSTRUCT: no ROI {name!r}")
        report["rtstruct"][name] = [round(got, 1), round(want, 1)]
        if abs(got - want) > TOLERANCE * want + 1e-9:
            fail(f"RTSTRUCT: {name!r} holds {got:.1f} mm^3, the job {want:.1f} mm^3")

    seg = hd.seg.segread(sys.argv[3])
    if seg.FrameOfReferenceUID != expected["frame_of_reference_uid"]:
        fail("SEG: FrameOfReferenceUID is not the source's")
    if str(seg.SegmentationType) != "BINARY":
        fail("SEG: not binary")
    labels = {int(s.SegmentNumber): str(s.SegmentLabel) for s in seg.SegmentSequence}
    nx, ny, nz = expected["dims"]
    for number, name in labels.items():
        vol = seg.get_volume(segment_numbers=[number], combine_segments=False)
        arr = np.asarray(vol.array)
        got = int(np.count_nonzero(arr))
        want = expected["labels"][name]
        report["seg"][name] = [got, want]
        if got != want:
            fail(f"SEG: segment {name!r} holds {got} voxels, the job {want}")
        if any(d > n for d, n in zip(sorted(arr.shape), sorted((nx, ny, nz)))):
            fail(f"SEG: a {arr.shape} volume, larger than the job's {nx} x {ny} x {nz}")
    if sorted(labels.values()) != sorted(expected["labels"]):
        fail(f"SEG: segments {sorted(labels.values())}")
    print(json.dumps(report))


if __name__ == "__main__":
    main()
