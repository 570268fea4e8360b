"""Stereo triangulation of picked left/right pixel pairs (left camera frame, mm): undistorted
epipolar distances, and a DLT triangulation refined by Gauss–Newton on the reprojection error.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputDataError
from ..io.calibration import StereoCalibration
from ..io.point_table import PointTable
from ..projection import project_stereo

#: A left/right pick reprojecting farther than this (px) from either pick is not one point.
MAX_REPROJECTION_PX = 4.0
#: A camera point nearer than this (mm) is not physical: it is what metres look like as mm.
MIN_DEPTH_MM = 1.0


def _normalized(calib: StereoCalibration, uv: np.ndarray, camera: str) -> np.ndarray:
    import cv2

    K, dist = (calib.left.K, calib.left.dist) if camera == "left" else (calib.right.K, calib.right.dist)
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    out = cv2.undistortPoints(np.asarray(uv, float).reshape(-1, 1, 2), K, dist, None, None, None, criteria)
    return out.reshape(-1, 2)


def epipolar_distance_px(calib: StereoCalibration, left_uv, right_uv) -> np.ndarray:
    """Distance (px, right image, undistorted) of each right pick from the left pick's epipolar line."""
    xl = np.c_[_normalized(calib, left_uv, "left"), np.ones(len(left_uv))]
    xr = np.c_[_normalized(calib, right_uv, "right"), np.ones(len(right_uv))]
    t = calib.T
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    lines = xl @ (tx @ calib.R).T  # epipolar lines in the right normalized image
    dist = np.abs(np.sum(lines * xr, axis=1)) / np.linalg.norm(lines[:, :2], axis=1)
    return dist * float(np.sqrt(calib.right.K[0, 0] * calib.right.K[1, 1]))


def triangulate_pixels(calib: StereoCalibration, left_uv, right_uv, *, iterations: int = 10):
    """Triangulate left/right pixel pairs ``(N, 2)`` into the left camera frame.

    A DLT on undistorted normalised coordinates, refined by *iterations* Gauss–Newton steps on the
    distorted pixel reprojection error in both images (``x_right = R x_left + T``, mm).

    Returns
    -------
    points, reprojection_px
        ``(N, 3)`` left-camera mm, and ``(N, 2)`` distance of each reprojection from the left and
        the right pick.
    """
    luv = np.asarray(left_uv, dtype=float).reshape(-1, 2)
    ruv = np.asarray(right_uv, dtype=float).reshape(-1, 2)
    n = len(luv)
    if n == 0:
        return np.zeros((0, 3)), np.zeros((0, 2))
    xl, xr = _normalized(calib, luv, "left"), _normalized(calib, ruv, "right")
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([calib.R, calib.T.reshape(3, 1)])
    pts = np.empty((n, 3))
    for i in range(n):
        A = np.stack(
            [
                xl[i, 0] * P1[2] - P1[0],
                xl[i, 1] * P1[2] - P1[1],
                xr[i, 0] * P2[2] - P2[0],
                xr[i, 1] * P2[2] - P2[1],
            ]
        )
        X = np.linalg.svd(A)[2][-1]
        pts[i] = X[:3] / X[3] if abs(X[3]) > 1e-12 else X[:3] * 1e9
    obs = np.hstack([luv, ruv])

    def predict(p):
        return np.hstack([project_stereo(calib, p, "left"), project_stereo(calib, p, "right")])

    for _ in range(iterations):
        r = predict(pts) - obs  # (n, 4)
        h = 1e-4 * np.maximum(1.0, np.abs(pts[:, 2:3]))
        J = np.empty((n, 4, 3))
        for k in range(3):
            step = np.zeros((n, 3))
            step[:, k] = h[:, 0]
            J[:, :, k] = (predict(pts + step) - predict(pts - step)) / (2 * h)
        JtJ = np.einsum("nik,nil->nkl", J, J) + 1e-9 * np.eye(3)
        Jtr = np.einsum("nik,ni->nk", J, r)
        delta = np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
        pts = pts - delta
        if np.all(np.abs(delta) < 1e-7):
            break
    r = predict(pts) - obs
    reproj = np.stack([np.linalg.norm(r[:, :2], axis=1), np.linalg.norm(r[:, 2:], axis=1)], axis=1)
    return pts, reproj


__all__ = ["epipolar_distance_px", "triangulate_pixels"]


def pixel_pairs_to_camera(
    calib: StereoCalibration,
    pixels: np.ndarray,
    table: PointTable,
    index: np.ndarray,
    *,
    max_reprojection_px: float = MAX_REPROJECTION_PX,
):
    """Triangulate the pixel pairs ``(M, 4)`` of *table* rows *index*: points and reprojection errors.

    Raises :class:`InputDataError`, naming the row, for a pixel outside the image, a pair reprojecting farther than
    *max_reprojection_px* (far from its epipolar line) or triangulating behind the camera.
    """
    w, h = calib.image_size
    for j, i in enumerate(index):
        for side, (u, v) in (("left", pixels[j, :2]), ("right", pixels[j, 2:])):
            if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
                raise InputDataError(
                    f"{table.row_name(i)}: {side} pixel ({u:g}, {v:g}) is outside the {w}x{h} image "
                    "(u is the column, v the row, from the top-left corner)",
                    path=table.path,
                )
    pts, reproj = triangulate_pixels(calib, pixels[:, :2], pixels[:, 2:])
    epi = epipolar_distance_px(calib, pixels[:, :2], pixels[:, 2:])
    for j, i in enumerate(index):
        if reproj[j].max() > max_reprojection_px:
            raise InputDataError(
                f"{table.row_name(i)}: the left and right pixels are not the same point for this calibration "
                f"(the right pick is {epi[j]:.1f} px from the left pick's epipolar line; reprojection error "
                f"{reproj[j].max():.1f} px > {max_reprojection_px:g} px)",
                path=table.path,
            )
        if not pts[j, 2] > MIN_DEPTH_MM:
            raise InputDataError(
                f"{table.row_name(i)}: the left and right pixels triangulate behind the camera "
                f"(z = {pts[j, 2]:.1f} mm); are the left and right columns swapped?",
                path=table.path,
            )
    return pts, reproj
