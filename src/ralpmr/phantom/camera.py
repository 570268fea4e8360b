"""The phantom's stereo endoscope: true calibration, pixel rays and projection.

OpenCV camera model (x right, y down, z forward, mm) with radial ``k1, k2`` and
tangential ``p1, p2`` distortion.  Rays are traced through the *centres* of pixels
(pixel ``(u, v)`` centre is at ``(u, v)`` in OpenCV's convention), so anything the
renderer reports for a pixel (e.g. the true depth) belongs to the ray that projects
exactly onto that pixel centre.
"""

from __future__ import annotations

import numpy as np

from ..io.calibration import CameraIntrinsics, StereoCalibration
from ..projection import project_points
from ..transforms import rotation_from_euler_deg

IMAGE_SIZE = (1280, 1024)


def make_stereo_calibration(rng: np.random.Generator, image_size=IMAGE_SIZE) -> StereoCalibration:
    """A plausible stereo endoscope: f ≈ 1000–1200 px, barrel distortion, ~5 mm baseline, 1–2° toe-in."""
    U = rng.uniform
    w, h = image_size

    def intrinsics(f):
        K = np.array(
            [[f, 0.0, w / 2 - 0.5 + U(-12, 12)], [0.0, f * U(0.998, 1.002), h / 2 - 0.5 + U(-10, 10)], [0, 0, 1.0]]
        )
        dist = np.array([U(-0.2, -0.1), U(0.02, 0.08), U(-6e-4, 6e-4), U(-6e-4, 6e-4), 0.0])
        return CameraIntrinsics(K, dist)

    f = U(1000, 1200)
    left = intrinsics(f)
    right = intrinsics(f * U(0.99, 1.01))
    baseline = U(4.7, 5.3)
    toe_in = U(1.0, 2.0)  # the right camera yaws toward the left one (+ about y)
    R = rotation_from_euler_deg(U(-0.3, 0.3), toe_in, U(-0.3, 0.3))
    centre_right = np.array([baseline, U(-0.05, 0.05), U(-0.05, 0.05)])  # in the left frame
    T = -R @ centre_right
    return StereoCalibration(
        image_size, left, right, R, T, rms_px=0.0, extras={"source": "ralpmr phantom (true calibration)"}
    )


def project(points_cam: np.ndarray, cam: CameraIntrinsics) -> np.ndarray:
    """Pixel coordinates (N, 2) of camera-frame points (N, 3) (:func:`ralpmr.projection.project_points`)."""
    return project_points(points_cam, cam.K, cam.dist)


def undistort_pixels(uv: np.ndarray, cam: CameraIntrinsics) -> np.ndarray:
    """Normalised undistorted coordinates (N, 2) of pixel positions, converged to ~1e-12 px.

    ``cv2.undistortPoints`` runs only 5 iterations by default (errors of ~1e-3 px at the
    image corners); the termination criteria here make it converge fully.
    """
    import cv2

    pts = np.ascontiguousarray(np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-14)
    return cv2.undistortPoints(pts, cam.K, cam.dist, criteria=crit).reshape(-1, 2)


def pixel_ray_grid(cam: CameraIntrinsics, image_size, border: int = 0) -> np.ndarray:
    """Normalised ray directions ``(x, y)`` of every pixel centre, shape ``(h + 2b, w + 2b, 2)``.

    ``grid[v + b, u + b]`` is the ray of pixel ``(u, v)``; the ray is ``(x, y, 1)`` so a hit at
    ray parameter ``t`` has depth ``z = t``.
    """
    w, h = image_size
    u, v = np.meshgrid(np.arange(-border, w + border, dtype=float), np.arange(-border, h + border, dtype=float))
    xy = undistort_pixels(np.stack([u.ravel(), v.ravel()], 1), cam)
    return xy.reshape(h + 2 * border, w + 2 * border, 2)
