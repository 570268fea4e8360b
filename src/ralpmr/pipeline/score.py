"""The one residual scorer of a registration (automatic, from a file, nudged or undone)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..register.result import INLIER_THRESHOLD_MM, residual_summary

if TYPE_CHECKING:
    from .records import Preop


def score_registration(preop: Preop, T_mri_to_camera, points) -> tuple[dict, np.ndarray]:
    """Residuals of the stereo points against the registered pre-op prostate.

    Every capture path (automatic, ``--use-registration``, nudge, undo) scores with this,
    so the same transform always gets the same numbers (a zero nudge changes none).  The
    distance is the registration's own (:func:`ralpmr.register.fuzzy.surface_residuals`:
    point-to-plane to the nearest pre-op surface point, plain distance off the model's
    edge), on every point: one k-d tree query bounded by the inlier threshold, milliseconds.
    What is farther than the threshold is not on the gland: those residuals are the
    threshold itself (the summary and the histogram use only the points under it, and a
    bounded search is ~2.5x faster on a capture, where most points lie on other tissue).

    Parameters
    ----------
    preop : Preop
        The case's pre-op (its prostate points and normals).
    T_mri_to_camera : (4, 4) array
        Patient LPS mm -> left camera mm.
    points : (N, 3) array
        Stereo points, left camera frame, mm (all of them: no subsampling).  They are
        rounded to float32 first, as ``points.ply`` stores them, so scoring a capture's
        points in memory and from its folder gives the same numbers.

    Returns
    -------
    summary : dict
        :func:`ralpmr.register.result.residual_summary` (inlier mean/median/p95, inlier
        fraction); NaN values become None so the dict is JSON-ready.
    residuals : (N,) array
        Distance of every point to the registered prostate surface, mm, at most
        :data:`~ralpmr.register.result.INLIER_THRESHOLD_MM`.
    """
    from ..register.fuzzy import surface_residuals

    pts = np.asarray(points, dtype=np.float32).astype(float).reshape(-1, 3)
    if not len(pts):
        residuals = np.empty(0)
    else:
        residuals = surface_residuals(
            np.asarray(T_mri_to_camera, float),
            np.asarray(preop.prostate_points, float),
            np.asarray(preop.prostate_normals, float),
            pts,
            below_mm=INLIER_THRESHOLD_MM,
        )
        residuals = np.minimum(residuals, INLIER_THRESHOLD_MM)
    summary = {k: (float(v) if np.isfinite(v) else None) for k, v in residual_summary(residuals).items()}
    return summary, residuals
