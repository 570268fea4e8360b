"""Camera projection: camera-frame points (mm) to image pixels, with OpenCV's lens model.

One implementation for every stage: the overlay's outlines, the registration's
central-region selection, landmark triangulation and the robot calibration.  Frames
follow OpenCV (x right, y down, z forward, mm); pixel centres are at integers.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .geometry import finite_rows

__all__ = ["NEAR_MM", "project_points", "project_stereo"]

#: Closest depth (mm) a point may have to be projected; nearer ones get NaN pixels.
NEAR_MM = 1.0


@lru_cache(maxsize=32)
def _max_valid_radius(dist: tuple[float, ...]) -> float:
    """Largest normalised radius up to which the radial distortion is monotonic.

    Beyond it the distortion polynomial folds back and far-off-axis points would
    land inside the image; such points are treated as not projectable.
    """
    d = np.zeros(8)
    d[: min(len(dist), 8)] = dist[:8]
    k1, k2, p1, p2, k3, k4, k5, k6 = d
    if not np.any(d[[0, 1, 4, 5, 6, 7]]):
        return np.inf
    r = np.linspace(0.0, 4.0, 4001)
    r2 = r * r
    num = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    den = 1 + k4 * r2 + k5 * r2**2 + k6 * r2**3
    with np.errstate(divide="ignore", invalid="ignore"):
        rd = r * num / den
    bad = ~np.isfinite(rd) | (den <= 0)
    inc = np.diff(rd) > 0
    stop = np.flatnonzero(~inc | bad[1:])
    return float(r[stop[0]]) if len(stop) else float(r[-1])


def _dist_tuple(dist) -> tuple[float, ...]:
    if dist is None:
        return ()
    return tuple(float(v) for v in np.asarray(dist, dtype=float).reshape(-1))


def project_points(points_cam, K, dist=None) -> np.ndarray:
    """Project camera-frame points to pixels with the OpenCV distortion model.

    Parameters
    ----------
    points_cam : (N, 3) array
        Points in the camera frame (mm).
    K : (3, 3) array
        Camera matrix.
    dist : array, optional
        OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6 ...]]).

    Returns
    -------
    (N, 2) float array
        Pixel coordinates (x right, y down; pixel centres at integers).  Rows
        are NaN for points that can't be projected: behind or within
        :data:`NEAR_MM` of the camera, or so far off-axis that the distortion
        model folds back.
    """
    import cv2

    P = np.asarray(points_cam, dtype=float).reshape(-1, 3)
    out = np.full((len(P), 2), np.nan)
    if len(P) == 0:
        return out
    K = np.asarray(K, dtype=float)
    d = _dist_tuple(dist)
    z = P[:, 2]
    ok = finite_rows(P) & (z > NEAR_MM)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.hypot(P[:, 0], P[:, 1]) / z
    ok &= r <= _max_valid_radius(d)
    if not np.any(ok):
        return out
    q = P[ok]
    if len(d) > 12 and any(d[12:]):
        # Tilted-sensor model (tau_x, tau_y): leave it to OpenCV.
        uv, _ = cv2.projectPoints(q.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.asarray(d))
        out[ok] = uv.reshape(-1, 2)
        return out
    # OpenCV's model in numpy (~5x faster than cv2.projectPoints, which also builds Jacobians).
    k = np.zeros(12)
    k[: min(len(d), 12)] = d[:12]
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = k
    x, y = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
    if any(d):
        r2 = x * x + y * y
        r4 = r2 * r2
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xy2 = 2 * x * y
        xd = x * radial + p1 * xy2 + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
        yd = y * radial + p1 * (r2 + 2 * y * y) + p2 * xy2 + s3 * r2 + s4 * r4
        x, y = xd, yd
    out[ok, 0] = K[0, 0] * x + K[0, 1] * y + K[0, 2]
    out[ok, 1] = K[1, 1] * y + K[1, 2]
    return out


def project_stereo(calib, points_left, camera: str = "left") -> np.ndarray:
    """Pixels of left-camera-frame points (mm) in the left or right image of a stereo pair.

    Parameters
    ----------
    calib : ralpmr.io.calibration.StereoCalibration
        The stereo calibration (``R``, ``T``: left → right camera).
    points_left
        ``(N, 3)`` points in the left camera frame, mm.
    camera
        ``"left"`` or ``"right"``.

    Returns
    -------
    numpy.ndarray
        ``(N, 2)`` pixel coordinates ``(u, v)`` with each camera's distortion; NaN as
        for :func:`project_points`.
    """
    p = np.asarray(points_left, dtype=float).reshape(-1, 3)
    if camera == "left":
        return project_points(p, calib.left.K, calib.left.dist)
    if camera != "right":
        raise ValueError(f"camera must be 'left' or 'right', got {camera!r}")
    p_right = p @ np.asarray(calib.R, dtype=float).T + np.asarray(calib.T, dtype=float).reshape(3)
    return project_points(p_right, calib.right.K, calib.right.dist)
