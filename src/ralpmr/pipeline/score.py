"""The one residual scorer of a registration (automatic, from a file, nudged or undone)."""

from __future__ import annotations

import numpy as np

from ..register.result import residual_summary
from ..transforms import apply_transform


def score_registration(preop: dict, T_mri_to_camera, points) -> tuple[dict, np.ndarray]:
    """Residuals of the stereo points against the registered pre-op prostate.

    Every capture path (automatic, ``--use-registration``, nudge, undo) scores with this,
    so the same transform always gets the same numbers (a zero nudge changes none).

    Parameters
    ----------
    preop : dict
        :func:`ralpmr.shape.preop.load_preop` output (``meshes["prostate"]`` is used).
    T_mri_to_camera : (4, 4) array
        Patient LPS mm -> left camera mm.
    points : (N, 3) array
        Stereo points, left camera frame, mm (all of them: no subsampling).

    Returns
    -------
    summary : dict
        :func:`ralpmr.register.result.residual_summary` (inlier mean/median/p95, inlier
        fraction); NaN values become None so the dict is JSON-ready.
    residuals : (N,) array
        Unsigned point-to-mesh distance of every point, mm.
    """
    from ..shape.metrics import point_to_mesh_distance

    V, F = preop["meshes"]["prostate"]
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    residuals = (
        point_to_mesh_distance(pts, apply_transform(np.asarray(T_mri_to_camera, float), V), F)
        if len(pts)
        else np.empty(0)
    )
    summary = {k: (float(v) if np.isfinite(v) else None) for k, v in residual_summary(residuals).items()}
    return summary, residuals
