"""The scene-prior start pose and the central-region selection.

The RALP view prior (``docs/coordinates.md``): the camera looks posteriorly at the prostate, apex at the top of the
image (:data:`ralpmr.transforms.R_LPS_TO_CAMERA_PRIOR`); the translation comes from the data.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..projection import project_points
from ..transforms import R_LPS_TO_CAMERA_PRIOR, apply_transform, make_transform, rotation_angle_deg, transform_scale

#: Default share of the image area kept around the centre (the RALP paper's "central 40 %").
DEFAULT_CENTRAL_FRACTION = 0.4


def central_region_mask(
    pixels: np.ndarray, image_size: tuple[int, int], fraction: float = DEFAULT_CENTRAL_FRACTION
) -> np.ndarray:
    """Pixels ``(N, 2)`` inside the centred window of the image's aspect covering *fraction* of its ``(w, h)``."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"central-region fraction must be in (0, 1], got {fraction}")
    w, h = float(image_size[0]), float(image_size[1])
    px = np.asarray(pixels, dtype=float).reshape(-1, 2)
    side = np.sqrt(fraction)
    half_w, half_h = 0.5 * side * w, 0.5 * side * h
    with np.errstate(invalid="ignore"):
        return (np.abs(px[:, 0] - 0.5 * w) <= half_w) & (np.abs(px[:, 1] - 0.5 * h) <= half_h)


def select_central_region(
    points_cam: np.ndarray,
    *,
    pixels: np.ndarray | None = None,
    image_size: tuple[int, int] | None = None,
    K: np.ndarray | None = None,
    fraction: float = DEFAULT_CENTRAL_FRACTION,
) -> np.ndarray:
    """Mask of the data points seen in the central part of the left image.

    From *pixels*, else from *points_cam* projected with *K*; every point without either or with ``fraction >= 1``.
    A missing *image_size* is twice the principal point.
    """
    n = len(points_cam)
    if fraction >= 1.0 or (pixels is None and K is None):
        return np.ones(n, dtype=bool)
    if pixels is None:
        pixels = project_points(points_cam, K)
    if image_size is None:
        if K is None:
            raise ValueError("image_size is needed to select the central region from pixel coordinates")
        Kf = np.asarray(K, dtype=float).reshape(3, 3)
        image_size = (2.0 * Kf[0, 2], 2.0 * Kf[1, 2])
    return central_region_mask(pixels, image_size, fraction)


def camera_facing(points_cam: np.ndarray, normals_cam: np.ndarray, min_cos: float = 0.0) -> np.ndarray:
    """Points whose outward normal faces the camera at the origin (cosine above *min_cos*)."""
    p = np.asarray(points_cam, dtype=float)
    n = np.asarray(normals_cam, dtype=float)
    dist = np.linalg.norm(p, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = -np.einsum("ij,ij->i", n, p) / dist
    return cos > min_cos


def initial_transform(
    model_points: np.ndarray, model_normals: np.ndarray, data_points: np.ndarray, R: np.ndarray | None = None
) -> np.ndarray:
    """``T_mri_to_camera`` with rotation *R* (default: the RALP view prior) and the translation from the data.

    The centre of the model's camera-facing part goes on the data's robust centre, then the front surface is
    shifted along the optical axis onto the data (median depth difference).
    """
    R = R_LPS_TO_CAMERA_PRIOR if R is None else np.asarray(R, dtype=float)[:3, :3]
    m = np.asarray(model_points, dtype=float)
    n = np.asarray(model_normals, dtype=float)
    d = np.asarray(data_points, dtype=float)
    center_d = np.median(d, axis=0)  # a centre that a minority of outliers cannot drag
    y = m @ R.T
    ny = n @ R.T
    # Far camera first (view direction +z), then once more with the perspective view.
    front = ny[:, 2] < -0.1
    if front.sum() < 10:
        front = np.ones(len(y), dtype=bool)
    t = center_d - y[front].mean(axis=0)
    for _ in range(2):
        f = camera_facing(y + t, ny, 0.1)
        if f.sum() >= 10:
            front = f
        t = t + center_d - (y[front] + t).mean(axis=0)
        # Depth: at each data point's (x, y) the front surface should have the data's z.
        yf = y[front] + t
        tree = cKDTree(yf[:, :2])
        _, j = tree.query(d[:, :2], k=1)
        t[2] += float(np.median(d[:, 2] - yf[j, 2]))
    return make_transform(R, t)


def transform_errors(T_est: np.ndarray, T_true: np.ndarray, point_mri: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in mm at *point_mri*) of *T_est* against *T_true*."""
    rotation = rotation_angle_deg(T_est[:3, :3] / transform_scale(T_est), T_true[:3, :3] / transform_scale(T_true))
    p = np.asarray(point_mri, dtype=float).reshape(1, 3)
    return rotation, float(np.linalg.norm(apply_transform(T_est, p) - apply_transform(T_true, p)))
