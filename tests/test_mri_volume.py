"""The MR volume for the viewer: LPS-aligned resampling of any acquisition, windowing, export (pre-op)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ralpmr.errors import InputDataError
from ralpmr.pipeline.preop import export_mri_volume
from ralpmr.pipeline.structures import read_mr_image
from ralpmr.scene.mri_volume import display_volume, resample_to_lps_grid, window_to_uint8
from ralpmr.transforms import make_transform, rotation_from_euler_deg


def test_resampling_an_oblique_volume_reproduces_a_linear_field():
    # Trilinear interpolation is exact for a linear field: value = L + 2 P + 3 S (in mm).
    T = make_transform(rotation_from_euler_deg(20, -10, 35), np.zeros(3))
    T[:3, :3] = T[:3, :3] @ np.diag([0.8, 0.8, 3.0])  # anisotropic voxels, oblique slices
    shape = (60, 60, 20)
    T[:3, 3] = -T[:3, :3] @ (np.array(shape) - 1) / 2.0  # the volume's centre at the LPS origin
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1).reshape(-1, 3)
    lps = ijk @ T[:3, :3].T + T[:3, 3]
    values = (lps @ np.array([1.0, 2.0, 3.0])).reshape(shape).astype(np.float32)
    lo, hi = np.array([-5.0, -5.0, -5.0]), np.array([5.0, 5.0, 5.0])
    grid, origin = resample_to_lps_grid(values, T, lo, hi, 1.0)
    assert grid.shape == (11, 11, 11)  # [z, y, x]
    z, y, x = np.meshgrid(*[np.arange(11)] * 3, indexing="ij")
    expected = (origin[0] + x) + 2 * (origin[1] + y) + 3 * (origin[2] + z)
    np.testing.assert_allclose(grid, expected, atol=1e-3)


def test_window_maps_the_tissue_range_to_bytes():
    grid = np.concatenate([np.zeros(100), np.linspace(100, 200, 1000)]).astype(np.float32)
    u8, (lo, hi) = window_to_uint8(grid)
    assert u8.dtype == np.uint8 and u8[:100].max() == 0 and u8.max() == 255
    assert 100 <= lo < 102 and 198 < hi <= 200


def test_export_from_the_phantom_dicom_series(phantom_dir, tmp_path):
    box = (np.array([[-10.0, -10, -10], [10, 10, 10]]), np.array([[0, 0, 1]]))
    centre = np.array(json.loads((phantom_dir / "truth" / "truth.json").read_text())["tumor_centroid_mri"])
    meshes = {"tumor_1": (box[0] + centre, box[1])}
    geo = export_mri_volume(phantom_dir / "case" / "mri", meshes, tmp_path, margin_mm=5.0)
    nx, ny, nz = geo["size_xyz"]
    data = (tmp_path / geo["file"]).read_bytes()
    assert len(data) == nx * ny * nz
    np.testing.assert_allclose(geo["origin_lps_mm"], centre - 15.0, atol=1e-3)
    vol = np.frombuffer(data, np.uint8).reshape(nz, ny, nx)
    assert vol.std() > 5  # real image content, not a blank
    values, T = read_mr_image(phantom_dir / "case" / "mri")
    assert values.ndim == 3 and T.shape == (4, 4)


def test_no_image_is_one_clear_error(tmp_path):
    (tmp_path / "mri").mkdir()
    with pytest.raises(InputDataError, match="no MR image"):
        read_mr_image(tmp_path / "mri")


def test_display_volume_coarsens_to_the_voxel_budget():
    values = np.arange(40 * 40 * 40, dtype=np.float32).reshape(40, 40, 40)
    T = np.diag([0.6, 0.6, 2.0, 1.0])  # finest acquired spacing 0.6 mm
    box = (np.array([[4.0, 4, 10], [20, 20, 60]]), np.array([[0, 0, 1]]))
    u8, geo = display_volume(values, T, {"prostate": box}, margin_mm=0.0, max_voxels=10_000)
    assert u8.dtype == np.uint8 and u8.shape == tuple(geo["size_xyz"][::-1])
    assert u8.size <= 10_000 and geo["spacing_mm"] > 0.6
    np.testing.assert_allclose(geo["origin_lps_mm"], [4.0, 4.0, 10.0])
    assert geo["file"] == "mri/volume.u8" and geo["frame"] == "DICOM patient LPS, mm"


def test_a_folder_mixing_two_series_says_which_one_the_viewer_shows(tmp_path, caplog):
    """The real PROSTATEx T2 series beside a 12-slice second series of it (an 'ADC' export) and a CT slice."""
    import logging

    import pydicom
    from conftest import shared
    from pydicom.uid import generate_uid

    src = shared("prostatex-0000-t2w-dicom") / "t2_tse_tra"
    mri = tmp_path / "mri"
    (mri / "t2").mkdir(parents=True)
    files = sorted(src.glob("*.dcm"))
    for f in files:
        (mri / "t2" / f.name).symlink_to(f)
    uid = generate_uid()
    for i, f in enumerate(files[:12]):
        ds = pydicom.dcmread(f)
        ds.SeriesInstanceUID, ds.SOPInstanceUID, ds.SeriesDescription = uid, generate_uid(), "ADC"
        ds.save_as(mri / f"adc_{i:02d}.dcm")
    with caplog.at_level(logging.WARNING, logger="ralpmr"):
        values, _ = read_mr_image(mri)
    assert values.shape[2] == 19  # the T2 series, which has the most slices
    (line,) = [r.getMessage() for r in caplog.records if "image series" in r.getMessage()]
    assert "2 image series; the viewer shows the MR series with the most slices" in line
    assert "'t2_tse_tra' (MR, 19 slices, t2/" in line
    assert "not shown: 'ADC' (MR, 12 slices, adc_" in line


def test_a_label_map_off_the_series_grid_is_warned_about(tmp_path, caplog):
    """The real PROSTATEx series with the real MSD label (another patient's): the viewer would show the wrong image.

    A label map drawn on the series itself (stored in NIfTI's RAS, axes reversed) gives no warning.
    """
    import logging

    import nibabel as nib
    from conftest import shared

    from ralpmr.io.dicom import read_series
    from ralpmr.io.nifti import RAS_TO_LPS

    src = shared("prostatex-0000-t2w-dicom") / "t2_tse_tra"
    msd = shared("msd-prostate-00-zonal-label") / "mask_00.nii"
    mri = tmp_path / "mri"
    (mri / "t2").mkdir(parents=True)
    for f in src.glob("*.dcm"):
        (mri / "t2" / f.name).symlink_to(f)
    series = read_series(mri / "t2", read_pixels=False)
    flip = np.diag([-1.0, 1.0, -1.0, 1.0])  # voxel axes i and k reversed, as a conversion may store them
    n_cols, n_rows, n_slices = series.shape[::-1]
    flip[:3, 3] = [n_cols - 1, 0, n_slices - 1]
    on_grid = np.zeros((n_cols, n_rows, n_slices), np.uint8)
    on_grid[150:200, 150:200, 5:12] = 1
    nib.save(nib.Nifti1Image(on_grid, np.linalg.inv(RAS_TO_LPS) @ series.affine @ flip), mri / "labels.nii")
    with caplog.at_level(logging.WARNING, logger="ralpmr"):
        read_mr_image(mri)
    assert not [r for r in caplog.records if "label map" in r.getMessage()]
    (mri / "labels.nii").unlink()
    (mri / "labels.nii").symlink_to(msd)
    with caplog.at_level(logging.WARNING, logger="ralpmr"):
        read_mr_image(mri)
    (line,) = [r.getMessage() for r in caplog.records if "label map" in r.getMessage()]
    assert "labels.nii: the label map is not on the grid of the MR series the viewer shows, 't2_tse_tra'" in line
