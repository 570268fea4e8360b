"""NIfTI label maps → LPS contours per slice, using the (oblique) affine; the real MSD zonal label."""

from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest

from conftest import shared
from ralpmr.errors import InputDataError
from ralpmr.io.nifti import label_contours, parse_label_key, read_label_volume
from ralpmr.shape.hybrid import polygon_area_centroid

MSD = "msd-prostate-00-zonal-label"


def test_synthetic_disc_stack_is_converted_from_ras_to_lps(tmp_path):
    lab = np.zeros((40, 40, 5), np.uint8)
    ii, jj = np.mgrid[:40, :40]
    for k in range(1, 4):
        lab[..., k][(ii - 20) ** 2 + (jj - 15) ** 2 <= 64] = 3
    affine = np.diag([0.5, 0.5, 2.0, 1.0])
    affine[:3, 3] = (10.0, -20.0, 30.0)  # RAS
    nib.save(nib.Nifti1Image(lab, affine), tmp_path / "labels.nii.gz")
    vol = read_label_volume(tmp_path / "labels.nii.gz")
    assert vol.values() == [3] and vol.slice_axis == 2
    contours = label_contours(vol, 3)
    assert len(contours) == 3
    _, centre = polygon_area_centroid(contours)
    ras = np.array([10 + 20 * 0.5, -20 + 15 * 0.5, 30 + 2 * 2.0])
    assert np.allclose(centre, ras * [-1, -1, 1], atol=0.05)
    area, _ = polygon_area_centroid(contours[:1])
    assert area == pytest.approx(np.pi * 16.0, rel=0.08)  # radius 8 px = 4 mm


def test_real_msd_label_geometry_and_volume():
    vol = read_label_volume(shared(MSD) / "mask_00.nii")
    assert vol.labels.shape == (320, 320, 15)
    assert vol.values() == [1, 2]
    assert np.allclose(vol.spacing, (0.6, 0.6, 4.0), atol=1e-3)
    # voxel (0,0,0) is RAS (-98.166, -105.467, -39.175) → LPS flips x and y
    assert np.allclose(vol.affine[:3, 3], (98.166, 105.467, -39.175), atol=1e-3)
    gland = label_contours(vol, [1, 2])
    tz = label_contours(vol, 2)
    pz = label_contours(vol, 1)
    assert len(tz) > 0 and len(pz) > 0
    # Σ (polygon area × slice spacing) ≈ the voxel volume (47.30 mL gland, 38.93 mL TZ)
    area, _ = polygon_area_centroid(gland)
    assert area * 4.0 / 1000 == pytest.approx(47.30, rel=0.04)
    area_tz, _ = polygon_area_centroid(tz)
    assert area_tz * 4.0 / 1000 == pytest.approx(38.93, rel=0.04)
    # contours lie in the oblique slice planes: constant offset along the slice normal per contour
    n = vol.affine[:3, 2] / np.linalg.norm(vol.affine[:3, 2])
    assert max(np.ptp(c @ n) for c in gland) < 1e-6


def test_bad_files(tmp_path):
    with pytest.raises(InputDataError, match="no such"):
        read_label_volume(tmp_path / "nope.nii")
    (tmp_path / "bad.nii").write_bytes(b"garbage")
    with pytest.raises(InputDataError, match="not a readable NIfTI"):
        read_label_volume(tmp_path / "bad.nii")
    nib.save(nib.Nifti1Image(np.random.default_rng(0).random((4, 4, 4)).astype(np.float32), np.eye(4)), tmp_path / "img.nii")
    with pytest.raises(InputDataError, match="non-integer"):
        read_label_volume(tmp_path / "img.nii")
    assert parse_label_key("1+2") == [1, 2]
    with pytest.raises(InputDataError):
        parse_label_key("Prostate")
