"""The one residual scorer of a registration (automatic, from a file, nudged or undone)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..register.result import INLIER_THRESHOLD_MM, residual_summary

if TYPE_CHECKING:
    from .records import Preop


def score_registration(preop: Preop, T_mri_to_camera, points) -> tuple[dict, np.ndarray]:
    """Residuals of the stereo *points* (camera mm) against the prostate registered by *T_mri_to_camera*.

    Every capture path (automatic, ``--use-registration``, nudge, undo) scores with this, so the
    same transform always gets the same numbers.  The distance is the registration's own
    (:func:`ralpmr.register.fuzzy.surface_residuals`) on every point, bounded by the inlier
    threshold (a farther point is not on the gland).  The points are rounded to float32 first,
    as ``points.ply`` stores them, so that scoring in memory and from the capture folder agree.

    Returns
    -------
    summary : dict
        :func:`ralpmr.register.result.residual_summary`, NaN as None (JSON-ready).
    residuals : (N,) array
        Distance of every point to the registered prostate surface, mm, at most the threshold.
    """
    from ..register.fuzzy import surface_residuals

    T = np.asarray(T_mri_to_camera, float)
    model, normals = np.asarray(preop.prostate_points, float), np.asarray(preop.prostate_normals, float)
    pts = np.asarray(points, dtype=np.float32).astype(float).reshape(-1, 3)
    residuals = np.full(len(pts), INLIER_THRESHOLD_MM)
    near = _near_box(pts, model @ T[:3, :3].T + T[:3, 3])
    if near.any():
        found = surface_residuals(T, model, normals, pts[near], below_mm=INLIER_THRESHOLD_MM)
        residuals[near] = np.minimum(found, INLIER_THRESHOLD_MM)
    summary = {k: (float(v) if np.isfinite(v) else None) for k, v in residual_summary(residuals).items()}
    return summary, residuals


def _near_box(points: np.ndarray, model_cam: np.ndarray) -> np.ndarray:
    """Points inside the registered model's bounding box grown by the bounded search's reach.

    The search reaches ``hypot(below_mm, 3)`` mm (1 % more against rounding): a point outside
    has no model point that close.
    """
    if not len(points) or not len(model_cam):
        return np.zeros(len(points), bool)
    reach = 1.01 * float(np.hypot(INLIER_THRESHOLD_MM, 3.0))
    near = np.ones(len(points), bool)
    for axis in range(3):  # per column: a reduction along axis 0 of (N, 3) is slow
        c = model_cam[:, axis]
        p = points[:, axis]
        near &= (p >= c.min() - reach) & (p <= c.max() + reach)
    return near
