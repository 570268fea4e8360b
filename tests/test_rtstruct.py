"""RTSTRUCT contours in LPS mm: the real sample files, a written file, frame-of-reference checks."""

from __future__ import annotations

import numpy as np
import pytest
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

from conftest import shared
from ralpmr.errors import InputDataError
from ralpmr.io.rtstruct import check_frame_of_reference, contour_normal, contour_planes, read_rtstruct

RTSTRUCT_STORAGE = "1.2.840.10008.5.1.4.1.1.481.3"


def write_rtstruct(path, frame_uid, rois: dict[str, list[np.ndarray]]):
    ds = Dataset()
    ds.file_meta = FileMetaDataset()
    ds.file_meta.MediaStorageSOPClassUID = RTSTRUCT_STORAGE
    ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.SOPClassUID = RTSTRUCT_STORAGE
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID
    ds.Modality = "RTSTRUCT"
    ref = Dataset()
    ref.FrameOfReferenceUID = frame_uid
    ds.ReferencedFrameOfReferenceSequence = Sequence([ref])
    ssroi, roic = [], []
    for number, (name, contours) in enumerate(rois.items(), start=1):
        r = Dataset()
        r.ROINumber = number
        r.ROIName = name
        r.ReferencedFrameOfReferenceUID = frame_uid
        ssroi.append(r)
        rc = Dataset()
        rc.ReferencedROINumber = number
        items = []
        for c in contours:
            it = Dataset()
            it.ContourGeometricType = "CLOSED_PLANAR"
            it.NumberOfContourPoints = len(c)
            it.ContourData = [f"{v:.4f}" for v in np.asarray(c).reshape(-1)]
            items.append(it)
        rc.ContourSequence = Sequence(items)
        roic.append(rc)
    ds.StructureSetROISequence = Sequence(ssroi)
    ds.ROIContourSequence = Sequence(roic)
    ds.save_as(path, enforce_file_format=True)


def circle(z, r=5.0, n=24, centre=(0.0, 0.0)):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([centre[0] + r * np.cos(t), centre[1] + r * np.sin(t), np.full(n, z)])


def test_written_structure_set_round_trips(tmp_path):
    frame = generate_uid()
    closed = np.vstack([circle(0.0), circle(0.0)[:1]])  # some writers repeat the first point
    write_rtstruct(tmp_path / "rs.dcm", frame, {"Prostate": [closed, circle(3.0)], "NVB_L": [circle(1.5, 1.0)]})
    s = read_rtstruct(tmp_path / "rs.dcm")
    assert s.roi_names == ["Prostate", "NVB_L"]
    assert s.frame_of_reference_uid == frame
    pro = s.roi("Prostate")
    assert len(pro.contours) == 2 and len(pro.contours[0]) == 24  # closing duplicate dropped
    assert np.allclose(pro.contours[1], circle(3.0), atol=1e-4)
    assert pro.slice_count() == 2 and s.roi("NVB_L").slice_count() == 1
    check_frame_of_reference(s, frame)
    with pytest.raises(InputDataError, match="frame of reference"):
        check_frame_of_reference(s, generate_uid())


def test_contour_planes_follow_an_oblique_normal():
    t = np.radians(30)
    rot = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    contours = [circle(z) @ rot.T for z in (0.0, 3.0, 6.0)]
    n = contour_normal(contours)
    assert abs(n @ rot[:, 2]) == pytest.approx(1.0, abs=1e-9)
    assert np.allclose(np.abs(np.diff(contour_planes(contours))), 3.0)


def test_pydicom_sample_without_preamble():
    s = read_rtstruct(shared("dicom-rtstruct-samples") / "pydicom" / "rtstruct.dcm")
    assert s.roi_names == ["patient", "Isocenter 1", "Isocenter 2"]
    patient = s.roi("patient")
    # stored as 5/6/6 points, each closed by repeating its first point (dropped on reading)
    assert [len(c) for c in patient.contours] == [4, 5, 5]
    assert np.allclose(patient.contours[0][0], (-200.0, 150.0, -200.0))
    assert len(s.roi("Isocenter 1").points) == 1 and not s.roi("Isocenter 1").contours


def test_dicompyler_breast_structure_set():
    folder = shared("dicom-rtstruct-samples") / "dicompyler-core-breast"
    s = read_rtstruct(folder / "rtss.dcm")
    assert s.roi_names[:4] == ["BODY", "Areola", "Borders", "Breast"]
    counts = {r.name: len(r.contours) for r in s.rois}
    assert counts["BODY"] == 141 and counts["Heart"] == 33 and counts["Lt Lung"] == 165 and counts["Areola"] == 0
    import pydicom

    ct = pydicom.dcmread(folder / "ct.0.dcm", stop_before_pixels=True)
    check_frame_of_reference(s, str(ct.FrameOfReferenceUID))  # same frame as its CT
    heart = s.roi("Heart")
    assert heart.slice_count() == 33  # one contour per axial CT slice
    z = sorted({round(float(c[:, 2].mean()), 2) for c in heart.contours})
    assert np.allclose(np.diff(z), np.median(np.diff(z)), atol=0.05)


def test_not_an_rtstruct(tmp_path):
    p = tmp_path / "x.dcm"
    p.write_bytes(b"nothing")
    with pytest.raises(InputDataError):
        read_rtstruct(p)
    with pytest.raises(InputDataError, match="no such"):
        read_rtstruct(tmp_path / "missing.dcm")
