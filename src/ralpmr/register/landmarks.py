"""Landmark registration: MRI points paired with points picked on the stereo endoscope (``docs/landmarks.md``).

Each landmark is an MRI point (LPS mm) and a left-camera point or a left and a right pixel (triangulated with the
stereo calibration); the pairs go through :func:`~.points.register_points`.  Row numbers are the CSV's line
numbers (header = 1), as a spreadsheet shows them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import InputDataError
from ..io.calibration import StereoCalibration
from ..io.point_table import CAMERA_COLUMNS, PIXEL_COLUMNS, PointTable, camera_or_pixel_rows, require_complete
from ..log import get_logger
from ..stereo.triangulation import MAX_REPROJECTION_PX, MIN_DEPTH_MM, pixel_pairs_to_camera
from ..transforms import apply_transform, transform_to_list
from .points import check_configuration, check_units, expected_tre, register_points
from .result import finite_or_none

log = get_logger("register.landmarks")

MRI_COLUMNS = ("mri_x", "mri_y", "mri_z")


@dataclass
class LandmarkPairs:
    """MRI landmarks paired with left-camera points from a CSV (``reprojection_px`` NaN for camera rows)."""

    table: PointTable
    mri: np.ndarray
    camera: np.ndarray
    reprojection_px: np.ndarray


def landmark_pairs(
    table: PointTable, calib: StereoCalibration | None = None, *, max_reprojection_px: float = MAX_REPROJECTION_PX
) -> LandmarkPairs:
    """Pair a landmark table's ``mri_*`` points with left-camera points (``cam_*``, or pixels and *calib*).

    Raises :class:`InputDataError` naming the table's file for no rows, a missing calibration, inconsistent picks,
    camera depths in metres, or metres against mm between the two sides.
    """
    if len(table) == 0:
        raise InputDataError("CSV has a header but no landmark rows", path=table.path)
    mri = require_complete(table, MRI_COLUMNS, "MRI")
    cam_rows, pix_rows = camera_or_pixel_rows(table)
    camera = np.full((len(table), 3), np.nan)
    reproj = np.full((len(table), 2), np.nan)
    if cam_rows.any():
        camera[cam_rows] = table.stack(CAMERA_COLUMNS)[cam_rows]
        for i in np.flatnonzero(cam_rows):
            if camera[i, 2] < MIN_DEPTH_MM:
                hint = " (metres instead of mm?)" if 0 < camera[i, 2] < MIN_DEPTH_MM else " (the camera looks along +z)"
                raise InputDataError(
                    f"{table.row_name(int(i))}: cam_z = {camera[i, 2]:g} mm is not in front of the endoscope{hint}",
                    path=table.path,
                )
    if pix_rows.any():
        if calib is None:
            raise InputDataError("rows give left/right pixels, so a stereo calibration is needed", path=table.path)
        index = np.flatnonzero(pix_rows)
        pts, rp = pixel_pairs_to_camera(
            calib, table.stack(PIXEL_COLUMNS)[pix_rows], table, index, max_reprojection_px=max_reprojection_px
        )
        camera[pix_rows] = pts
        reproj[pix_rows] = rp
    check_configuration(mri, "MRI landmarks", path=table.path)
    check_configuration(camera, "camera landmarks", path=table.path)
    check_units(mri, camera, "MRI", "camera", path=table.path)
    return LandmarkPairs(table, mri, camera, reproj)


def register_landmarks(
    pairs: LandmarkPairs, *, similarity: bool = False, tumor_centroid_mri=None, outliers: str = "ransac"
) -> dict:
    """Fit ``T_mri_to_camera`` to landmark pairs: the ``registration.json`` content.

    ``"failed"`` when fewer than half of the pairs (or fewer than 3) agree; the expected TRE at the tumour uses the
    FLE estimated from the inlier FRE.
    """
    t0 = time.perf_counter()
    reg = register_points(pairs.mri, pairs.camera, similarity=similarity, outliers=outliers)
    rows = [int(r) for r in pairs.table.rows]
    n = len(rows)
    status, reason = "ok", ""
    if reg.inliers.sum() < 3 or reg.inlier_fraction < 0.5:
        status = "failed"
        reason = (
            f"only {int(reg.inliers.sum())} of {n} landmark pairs agree with each other; "
            "check the picks of the rows listed in outliers"
        )
    tre = tumor_camera = None
    if tumor_centroid_mri is not None:
        tumor = np.asarray(tumor_centroid_mri, dtype=float).reshape(3)
        tre = finite_or_none(expected_tre(pairs.mri[reg.inliers], tumor, reg.fle_mm))
        tumor_camera = apply_transform(reg.T, tumor).tolist()
    result = {
        "status": status,
        "reason": reason,
        "method": "landmarks",
        "T_mri_to_camera": transform_to_list(reg.T),
        "similarity": bool(similarity),
        "scale": float(reg.scale),
        "n_pairs": n,
        "n_inliers": int(reg.inliers.sum()),
        "rows": rows,
        "labels": list(pairs.table.labels),
        "mean_residual_mm": reg.mean_residual_mm,
        "fre_mm": [float(v) for v in reg.residuals_mm],
        "fre_rms_mm": reg.fre_rms_mm,
        "fle_estimate_mm": finite_or_none(reg.fle_mm),
        "expected_tre_mm_at_tumor": tre,
        "tumor_centroid_camera": tumor_camera,
        "outliers": [rows[i] for i in reg.outliers],
        "inlier_fraction": reg.inlier_fraction,
        "outlier_method": reg.method,
        "reprojection_px": [
            None if not np.isfinite(r[0]) else [float(r[0]), float(r[1])] for r in pairs.reprojection_px
        ],
        "camera_points_mm": pairs.camera.tolist(),
        "notes": list(reg.notes),
        "seconds": time.perf_counter() - t0,
    }
    if reg.outliers.size:
        log.warning("landmark rows %s disagree with the others and were left out", result["outliers"])
    return result
