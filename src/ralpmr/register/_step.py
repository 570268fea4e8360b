"""One damped, robustly weighted point-to-plane Gauss–Newton step, shared by the polish and the
confidence probes so both move a pose the same way."""

from __future__ import annotations

import numpy as np

from ..transforms import make_transform


def point_to_plane_step(y, n, r, w, max_step_deg: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Solve one weighted point-to-plane step about the weighted centroid of the model points.

    Parameters
    ----------
    y, n : (N, 3) arrays
        Paired model points and their unit normals, camera frame (mm).
    r : (N,) array
        Signed point-to-plane residuals (mm).
    w : (N,) array
        Weights (Tukey × any per-point weight).
    max_step_deg : float
        Rotations larger than this are scaled down to it.

    Returns
    -------
    c : (3,) array
        The centre the rotation turns about.
    x : (6,) array
        Rotation vector (rad) and translation (mm), the rotation clamped to *max_step_deg*.
    angle : float
        The rotation's size before clamping (rad).
    """
    c = np.average(y, axis=0, weights=w)
    J = np.hstack([np.cross(y - c, n), n])
    JW = J * w[:, None]
    H = JW.T @ J
    # Levenberg damping: directions the surface leaves loose (a slide along a flat
    # patch) must not take large steps on noise.
    H += 1e-2 * np.diag(np.diag(H)) + 1e-9 * np.trace(H) * np.eye(6)
    x = np.linalg.solve(H, JW.T @ r)
    angle = float(np.linalg.norm(x[:3]))
    if angle > np.radians(max_step_deg):
        x[:3] *= np.radians(max_step_deg) / angle
    return c, x, angle


def apply_step(T: np.ndarray, c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``T`` moved by step *x* (rotation about *c*, then translation), left-multiplied."""
    from scipy.spatial.transform import Rotation

    Rs = Rotation.from_rotvec(x[:3]).as_matrix()
    return make_transform(Rs, c - Rs @ c + x[3:]) @ T
