"""Fault catalogue — MRI input and contours (``ralpmr preop``).

Each fault: exit code, one message line naming the file and the problem, and every
earlier output (the case's previous ``preop/``) byte-identical afterwards.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pydicom
import pytest

from .conftest import assert_fault, cli, snapshot

PREOP_ORGANS = ["--organs", "prostate"]


@pytest.fixture
def mri_case(fault_base, tmp_path):
    """A private copy of the fault case's MRI and its earlier pre-op (a re-run must not touch it)."""
    dst = tmp_path / "case"
    dst.mkdir()
    for name in ("mri", "preop"):
        shutil.copytree(fault_base / name, dst / name)
    shutil.copy(fault_base / "case.json", dst)
    shutil.copy(fault_base / "calibration.json", dst)
    return dst


def _slice(case, k=13):
    return case / "mri" / f"MR{k:04d}.dcm"


def test_mri_empty_folder(mri_case):
    shutil.rmtree(mri_case / "mri")
    (mri_case / "mri").mkdir()
    before = snapshot(mri_case)
    assert_fault(cli("preop", mri_case), names=mri_case, says="no MRI", before=before, root=mri_case)


def test_mri_truncated_slice_pixel_data(mri_case):  # issue #16 row 8
    s = _slice(mri_case)
    s.write_bytes(s.read_bytes()[:-5000])
    before = snapshot(mri_case)
    assert_fault(cli("preop", mri_case), names=s, says="pixel data is truncated", before=before, root=mri_case)


def test_mri_slice_cut_in_its_header(mri_case):
    s = _slice(mri_case)
    s.write_bytes(s.read_bytes()[:700])
    before = snapshot(mri_case)
    assert_fault(cli("preop", mri_case), names=s, says="pixel data is missing|truncated|unreadable",
                 before=before, root=mri_case)


def test_mri_duplicate_slice(mri_case):
    shutil.copy(_slice(mri_case, 13), mri_case / "mri" / "MR9999.dcm")
    ds = pydicom.dcmread(mri_case / "mri" / "MR9999.dcm")
    ds.SOPInstanceUID = pydicom.uid.generate_uid()
    ds.save_as(mri_case / "mri" / "MR9999.dcm")
    before = snapshot(mri_case)
    assert_fault(cli("preop", mri_case), says="share one position", before=before, root=mri_case)


def test_mri_slice_of_another_matrix_size(mri_case):
    s = _slice(mri_case)
    ds = pydicom.dcmread(s)
    px = ds.pixel_array[:-8]
    ds.Rows = px.shape[0]
    ds.PixelData = px.tobytes()
    ds.save_as(s)
    before = snapshot(mri_case)
    assert_fault(cli("preop", mri_case), says="different matrix sizes", before=before, root=mri_case)


def test_mri_slice_with_another_orientation(mri_case):
    s = _slice(mri_case)
    ds = pydicom.dcmread(s)
    ds.ImageOrientationPatient = [1, 0, 0, 0, 0, -1]
    ds.save_as(s)
    before = snapshot(mri_case)
    assert_fault(cli("preop", mri_case), names=s, says="ImageOrientationPatient", before=before, root=mri_case)


def _nifti_case(root, image_shape, label_shape, labels_dtype=np.uint8, label_values=None):
    import nibabel as nib

    (root / "mri").mkdir(parents=True)
    img = np.zeros(image_shape, np.int16)
    nib.save(nib.Nifti1Image(img, np.diag([0.5, 0.5, 3.0, 1.0])), str(root / "mri" / "image.nii.gz"))
    lab = np.zeros(label_shape, labels_dtype)
    c = np.array(label_shape) // 2
    lab[c[0] - 10:c[0] + 10, c[1] - 10:c[1] + 10, c[2] - 4:c[2] + 4] = 1 if label_values is None else label_values
    nib.save(nib.Nifti1Image(lab, np.diag([0.5, 0.5, 3.0, 1.0])), str(root / "mri" / "labels.nii.gz"))
    return root


def test_mri_nifti_labels_on_another_grid(tmp_path):  # issue #16 row 7
    case = _nifti_case(tmp_path / "case", (96, 96, 24), (80, 96, 20))
    before = snapshot(case)
    line = assert_fault(cli("preop", case), names=case / "mri" / "labels.nii.gz", says="80x96x20.*96x96x24",
                        before=before, root=case)
    assert "image.nii.gz" in line


def test_mri_nifti_labels_not_integer(tmp_path):
    case = _nifti_case(tmp_path / "case", (96, 96, 24), (96, 96, 24), np.float32, 0.37)
    before = snapshot(case)
    assert_fault(cli("preop", case), names=case / "mri" / "labels.nii.gz", says="non-integer", before=before, root=case)


def test_mri_nifti_labels_corrupt(tmp_path):
    case = _nifti_case(tmp_path / "case", (96, 96, 24), (96, 96, 24))
    (case / "mri" / "labels.nii.gz").write_bytes(b"\x1f\x8b not really gzip")
    before = snapshot(case)
    assert_fault(cli("preop", case), names=case / "mri" / "labels.nii.gz", says="not a readable NIfTI",
                 before=before, root=case)


def test_mri_case_json_not_json(mri_case):
    (mri_case / "case.json").write_text("{roi_map: prostate")
    before = snapshot(mri_case)
    assert_fault(cli("preop", mri_case), names=mri_case / "case.json", says="not readable JSON", before=before, root=mri_case)


def test_contours_roi_map_to_unknown_organ(mri_case):
    (mri_case / "case.json").write_text(json.dumps({"roi_map": {"Prostate": "prostrate"}}))
    before = snapshot(mri_case)
    assert_fault(cli("preop", mri_case), names=mri_case / "case.json", says="unknown organ 'prostrate'",
                 before=before, root=mri_case)


def _shifted_rtstruct(src, dst, dx_mm=10.0):
    ds = pydicom.dcmread(src)
    ds.SOPInstanceUID = pydicom.uid.generate_uid()
    ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    for rc in ds.ROIContourSequence:
        for c in getattr(rc, "ContourSequence", []):
            pts = np.asarray(c.ContourData, float).reshape(-1, 3)
            pts[:, 0] += dx_mm
            c.ContourData = [f"{v:.4f}" for v in pts.ravel()]
    ds.save_as(dst)


def test_contours_two_rtstructs_that_disagree(mri_case, fault_base):  # issue #16 row 6
    a, b = mri_case / "mri" / "rtstruct.dcm", mri_case / "mri" / "rtstruct_shifted.dcm"
    _shifted_rtstruct(a, b)
    before = snapshot(mri_case)
    line = assert_fault(cli("preop", mri_case, *PREOP_ORGANS), names=[a, b], says="disagree.*10.0 mm.*case.json",
                        before=before, root=mri_case)
    assert '"rtstruct"' in line
    # case.json names the one to use: then it is used (and the model is not 10 mm off)
    meta = json.loads((mri_case / "case.json").read_text())
    (mri_case / "case.json").write_text(json.dumps({**meta, "rtstruct": "rtstruct.dcm"}))
    ok = cli("preop", mri_case, *PREOP_ORGANS)
    assert ok.rc == 0, ok.err
    from ralpmr.io.ply import read_ply

    centre = read_ply(mri_case / "preop" / "models" / "prostate.ply")["vertices"].mean(axis=0)
    centre_unshifted = read_ply(fault_base / "preop" / "models" / "prostate.ply")["vertices"].mean(axis=0)
    assert np.linalg.norm(centre - centre_unshifted) < 0.5


def test_contours_case_json_names_a_missing_rtstruct(mri_case):
    meta = json.loads((mri_case / "case.json").read_text())
    (mri_case / "case.json").write_text(json.dumps({**meta, "rtstruct": "nope.dcm"}))
    before = snapshot(mri_case)
    assert_fault(cli("preop", mri_case), names=[mri_case / "case.json", "nope.dcm"], says="no such RTSTRUCT",
                 before=before, root=mri_case)


def test_contours_no_prostate_roi(mri_case):
    rs = mri_case / "mri" / "rtstruct.dcm"
    ds = pydicom.dcmread(rs)
    for roi in ds.StructureSetROISequence:
        if roi.ROIName == "Prostate":
            roi.ROIName = "Gland_X"
    ds.save_as(rs)
    before = snapshot(mri_case)
    assert_fault(cli("preop", mri_case), names=mri_case / "mri", says="no prostate ROI.*'Gland_X'", before=before,
                 root=mri_case)


def test_contours_frame_of_reference_mismatch(mri_case):
    rs = mri_case / "mri" / "rtstruct.dcm"
    ds = pydicom.dcmread(rs)
    other = pydicom.uid.generate_uid()
    ds.ReferencedFrameOfReferenceSequence[0].FrameOfReferenceUID = other
    for roi in ds.StructureSetROISequence:
        roi.ReferencedFrameOfReferenceUID = other
    ds.save_as(rs)
    before = snapshot(mri_case)
    assert_fault(cli("preop", mri_case), says="[Ff]rame", before=before, root=mri_case)


def test_contours_rtstruct_only_no_images_no_labels(tmp_path, fault_base):
    case = tmp_path / "case"
    (case / "mri").mkdir(parents=True)
    (case / "mri" / "notes.txt").write_text("contours to follow")
    before = snapshot(case)
    assert_fault(cli("preop", case), names=case / "mri", says="no contours", before=before, root=case)


def test_mri_replaced_while_preop_runs(mri_case, monkeypatch):
    # a series copied in while pre-op reads it: before, the models of the mix were saved under the
    # digest of the first read (exit 0), and reused by the next `--reuse` as the new series' own
    import ralpmr.pipeline.preop as preop

    original = preop.model_organs

    def a_slice_is_replaced(*args, **kwargs):
        models = original(*args, **kwargs)
        with open(_slice(mri_case), "ab") as fh:  # the copy of a slice lands late
            fh.write(b"\0" * 16)
        return models

    monkeypatch.setattr(preop, "model_organs", a_slice_is_replaced)
    before = snapshot(mri_case)
    r = cli("preop", mri_case, *PREOP_ORGANS)
    before["mri/MR0013.dcm"] = snapshot(mri_case)["mri/MR0013.dcm"]  # the change the test made
    assert_fault(r, names=mri_case / "mri", says="changed while pre-op read it.*nothing was saved", before=before,
                 root=mri_case)
