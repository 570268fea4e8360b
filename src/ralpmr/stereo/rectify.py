"""Stereo rectification at a chosen working resolution, and the left-image sample grid.

SGBM runs on rectified images, usually at a reduced *scale* of the calibration's
resolution.  The pair is first shrunk with area averaging (no aliasing), then
remapped with maps built for the shrunk calibration, so one ``remap`` does
undistortion + rectification.  The scaled intrinsics keep OpenCV's pixel-centre
convention: pixel ``x`` at full size is ``(x + 0.5)·s − 0.5`` at scale ``s``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..io.calibration import CameraIntrinsics, StereoCalibration


@dataclass(frozen=True, eq=False)
class Rectification:
    """Rectifying maps and matrices of a calibration at one working scale.

    Attributes
    ----------
    scale : working size / calibration size
    size : (w, h) of the rectified working images
    R1, R2 : rotations unrectified → rectified camera frame (left, right)
    P1, P2, Q : ``cv2.stereoRectify`` projections and disparity-to-depth matrix (working pixels)
    maps_left, maps_right : ``cv2.remap`` maps (fixed-point) for the working-size images
    """

    scale: float
    size: tuple[int, int]
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    maps_left: tuple[np.ndarray, np.ndarray]
    maps_right: tuple[np.ndarray, np.ndarray]
    left_working: CameraIntrinsics

    @property
    def focal_px(self) -> float:
        return float(self.P1[0, 0])

    @property
    def baseline_mm(self) -> float:
        return float(abs(self.P2[0, 3] / self.P2[0, 0]))


def scale_intrinsics(cam: CameraIntrinsics, scale: float) -> CameraIntrinsics:
    """Intrinsics for an image resized by *scale* (pixel-centre convention)."""
    off = 0.5 * scale - 0.5
    S = np.array([[scale, 0.0, off], [0.0, scale, off], [0.0, 0.0, 1.0]])
    return CameraIntrinsics(S @ cam.K, cam.dist)


def working_size(image_size: tuple[int, int], scale: float) -> tuple[int, int]:
    return max(1, int(round(image_size[0] * scale))), max(1, int(round(image_size[1] * scale)))


def _key(calib: StereoCalibration) -> bytes:
    parts = [
        np.asarray(calib.image_size, float),
        calib.left.K,
        calib.left.dist,
        calib.right.K,
        calib.right.dist,
        calib.R,
        calib.T,
    ]
    return (
        b"".join(np.ascontiguousarray(p, dtype=np.float64).tobytes() for p in parts)
        + str(len(calib.left.dist)).encode()
    )


_CACHE: dict = {}


def compute_rectification(calib: StereoCalibration, scale: float = 1.0, alpha: float = 0.0) -> Rectification:
    """Rectification of *calib* for working images at *scale* (cached per calibration).

    ``alpha = 0`` crops to valid pixels only (as ``cv2.stereoRectify``'s ``alpha``);
    rectification uses ``CALIB_ZERO_DISPARITY``, so a converged endoscope gives
    negative disparities for far points — hence the signed search range.
    """
    import cv2

    key = (_key(calib), round(float(scale), 6), round(float(alpha), 6))
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    size = working_size(calib.image_size, scale)
    sx, sy = size[0] / calib.image_size[0], size[1] / calib.image_size[1]
    left = scale_intrinsics(calib.left, sx)
    right = scale_intrinsics(calib.right, sx)
    if abs(sx - sy) > 1e-3:  # non-uniform rounding: apply the exact per-axis factor on y
        for cam in (left, right):
            cam.K[1, 1] *= sy / sx
            cam.K[1, 2] = (cam.K[1, 2] + 0.5) * sy / sx - 0.5
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        left.K,
        left.dist,
        right.K,
        right.dist,
        size,
        np.ascontiguousarray(calib.R),
        np.ascontiguousarray(calib.T).reshape(3, 1),  # OpenCV 5 rejects a flat T
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=alpha,
    )
    ml = cv2.initUndistortRectifyMap(left.K, left.dist, R1, P1, size, cv2.CV_16SC2)
    mr = cv2.initUndistortRectifyMap(right.K, right.dist, R2, P2, size, cv2.CV_16SC2)
    rect = Rectification(float(scale), size, R1, R2, P1, P2, Q, ml, mr, left)
    if len(_CACHE) > 8:
        _CACHE.clear()
    _CACHE[key] = rect
    return rect


def rectify_pair(left: np.ndarray, right: np.ndarray, rect: Rectification) -> tuple[np.ndarray, np.ndarray]:
    """Shrink (area average) and rectify a full-size pair into the working geometry of *rect*."""
    import cv2

    out = []
    for img, maps in ((left, rect.maps_left), (right, rect.maps_right)):
        if (img.shape[1], img.shape[0]) != rect.size:
            img = cv2.resize(img, rect.size, interpolation=cv2.INTER_AREA)
        out.append(cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
    return out[0], out[1]


def sample_grid(calib: StereoCalibration, rect: Rectification, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Every *step*-th pixel of the full-size left image and its position in the rectified working image.

    Returns
    -------
    pixels : (N, 2) float — (x, y) in the left unrectified full-size image
    rectified : (N, 2) float32 — (x, y) in the rectified working-size left image
    """
    import cv2

    key = ("grid", _key(calib), int(step), rect.scale, id(rect))  # rect is cached, so its id is stable
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    w, h = calib.image_size
    off = step // 2
    xs, ys = np.arange(off, w, step, dtype=float), np.arange(off, h, step, dtype=float)
    gx, gy = np.meshgrid(xs, ys)
    pixels = np.stack([gx.ravel(), gy.ravel()], axis=1)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    s = np.array([rect.size[0] / w, rect.size[1] / h])
    # Full-size pixel → working pixel is affine, so distortion is undone in working pixels.
    pw = pixels * s + (0.5 * s - 0.5)
    work = rect.left_working
    rectified = (
        cv2.undistortPoints(
            np.ascontiguousarray(pw.reshape(-1, 1, 2)), work.K, work.dist, R=rect.R1, P=rect.P1, criteria=crit
        )
        .reshape(-1, 2)
        .astype(np.float32)
    )
    _CACHE[key] = (pixels, rectified)
    return pixels, rectified
