"""Checkerboard calibration views rendered through the true (distorted) stereo endoscope.

The board is a plane, so each pixel's ray meets it where the inverse homography
``[r1 r2 t]^-1`` of its undistorted normalised coordinates says: exact, and cheap.
Edge pixels are anti-aliased by 4×4 supersampling (sub-pixel rays interpolated from the
exact per-pixel ray grid, whose curvature is far too small for bilinear interpolation
to matter), then the image is lightly blurred and given sensor noise.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from ..io.calibration import CameraIntrinsics, StereoCalibration
from ..transforms import make_transform, rotation_from_euler_deg
from .camera import project


@dataclass(frozen=True)
class Board:
    """A checkerboard with ``cols`` × ``rows`` inner corners of ``square_mm`` squares and a white rim.

    Board frame: origin at the first inner corner, x along the ``cols`` corners, y along
    the ``rows`` corners, z into the board (away from a camera that sees its front).
    """

    cols: int = 9
    rows: int = 6
    square_mm: float = 5.0
    rim_squares: float = 1.0

    def outline(self) -> np.ndarray:
        """The four corners of the white card (board frame, mm)."""
        s, m = self.square_mm, (1.0 + self.rim_squares) * self.square_mm
        x0, x1 = -m, (self.cols - 1) * s + m
        y0, y1 = -m, (self.rows - 1) * s + m
        return np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float)

    def center(self) -> np.ndarray:
        return np.array([(self.cols - 1) * self.square_mm / 2, (self.rows - 1) * self.square_mm / 2, 0.0])

    def to_dict(self) -> dict:
        return {"inner_corners": [self.cols, self.rows], "square_mm": self.square_mm}


def _in_view(points_cam: np.ndarray, cam: CameraIntrinsics, size, margin: float) -> bool:
    if np.any(points_cam[:, 2] <= 1.0):
        return False
    uv = project(points_cam, cam)
    w, h = size
    return bool(
        np.all(
            (uv[:, 0] >= margin) & (uv[:, 0] <= w - 1 - margin) & (uv[:, 1] >= margin) & (uv[:, 1] <= h - 1 - margin)
        )
    )


def sample_board_poses(
    calib: StereoCalibration,
    board: Board,
    n: int,
    rng: np.random.Generator,
    depth_mm=(60.0, 115.0),
    max_tilt_deg: float = 40.0,
) -> list[np.ndarray]:
    """*n* poses ``T_board_to_left`` with the whole card inside both images, spread over the field.

    Targets for the board centre are spread over a jittered grid of image positions;
    tilts go up to *max_tilt_deg* about a random in-plane axis.
    """
    w, h = calib.image_size
    T_lr = calib.T_left_to_right
    outline = board.outline()
    grid = [(gx, gy) for gy in (0.3, 0.5, 0.7) for gx in (0.25, 0.42, 0.58, 0.75)]
    poses: list = []
    k = 0
    attempts = 0
    while len(poses) < n:
        gx, gy = grid[k % len(grid)]
        attempts += 1
        shrink = min(1.0, 40.0 / max(attempts, 1))  # fall back toward the centre if a target keeps failing
        u = w * (0.5 + (gx - 0.5) * shrink + rng.uniform(-0.06, 0.06))
        v = h * (0.5 + (gy - 0.5) * shrink + rng.uniform(-0.06, 0.06))
        z = rng.uniform(*depth_mm)
        K = calib.left.K
        xy = ((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1])  # only a target: distortion doesn't matter
        centre = np.array([xy[0] * z, xy[1] * z, z])
        axis_angle = rng.uniform(0, 2 * np.pi)
        tilt = rng.uniform(0.25, 1.0) * max_tilt_deg
        R_tilt = rotation_from_euler_deg(tilt * np.cos(axis_angle), tilt * np.sin(axis_angle), 0.0)
        R = R_tilt @ rotation_from_euler_deg(0, 0, rng.uniform(-25, 25))
        T = make_transform(R, centre - R @ board.center())
        pts_l = outline @ T[:3, :3].T + T[:3, 3]
        pts_r = pts_l @ T_lr[:3, :3].T + T_lr[:3, 3]
        if _in_view(pts_l, calib.left, calib.image_size, 12) and _in_view(pts_r, calib.right, calib.image_size, 12):
            poses.append(T)
            k += 1
            attempts = 0
    return poses


@functools.lru_cache(maxsize=4)
def _background_cached(image_size, K_key) -> tuple[np.ndarray, np.ndarray]:
    w, h = image_size
    cx, cy = K_key
    xx = np.arange(w, dtype=np.float32)[None, :]
    yy = np.arange(h, dtype=np.float32)[:, None]
    bg = 0.22 + 0.05 * np.sin(xx / 97.0 + 1.3) * np.cos(yy / 71.0)
    vignette = 1.0 - 0.3 * (((xx - cx) ** 2 + (yy - cy) ** 2) / (0.5 * np.hypot(w, h)) ** 2)
    bg, vignette = bg.astype(np.float32), vignette.astype(np.float32)
    bg.flags.writeable = vignette.flags.writeable = False
    return bg, vignette


def _background(image_size, cam: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """A dim smooth background and the vignetting field (shared by every view of one camera)."""
    return _background_cached(tuple(image_size), (float(cam.K[0, 2]), float(cam.K[1, 2])))


def _board_class(Hi: np.ndarray, board: Board, xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
    """0 = off the card, 1 = white, 2 = black, for rays ``(xn, yn, 1)``."""
    q = Hi[2, 0] * xn + Hi[2, 1] * yn + Hi[2, 2]
    bx = (Hi[0, 0] * xn + Hi[0, 1] * yn + Hi[0, 2]) / q
    by = (Hi[1, 0] * xn + Hi[1, 1] * yn + Hi[1, 2]) / q
    out = board.outline()
    on_card = (bx >= out[0, 0]) & (bx <= out[2, 0]) & (by >= out[0, 1]) & (by <= out[2, 1]) & (q > 0)
    i, j = np.floor(bx / board.square_mm), np.floor(by / board.square_mm)
    black = (i >= -1) & (i < board.cols) & (j >= -1) & (j < board.rows) & ((i + j) % 2 == 0)
    return on_card.astype(np.int8) + (on_card & black).astype(np.int8)


def render_board_view(
    T_board_to_cam: np.ndarray,
    cam: CameraIntrinsics,
    image_size,
    ray_grid: np.ndarray,
    board: Board,
    rng: np.random.Generator,
    supersample: int = 4,
) -> np.ndarray:
    """One camera's view of the board, (h, w, 3) uint8.

    *ray_grid* is the camera's :func:`~ralpmr.phantom.camera.pixel_ray_grid` with a one-pixel
    border.  Pixels whose 3×3 neighbourhood is one class (card off/white/black) take the
    centre ray; the others — the edges — average ``supersample``² sub-pixel rays, blended
    bilinearly from the exact pixel-centre rays (the ray map is so nearly linear over a
    pixel that this costs ~1e-5 px).
    """
    import cv2
    from scipy.ndimage import maximum_filter, minimum_filter

    w, h = image_size
    bg, vignette = _background(image_size, cam)
    uv = project(board.outline() @ T_board_to_cam[:3, :3].T + T_board_to_cam[:3, 3], cam)
    x0, y0 = np.maximum(np.floor(uv.min(0)).astype(int) - 3, 0)
    x1, y1 = np.minimum(np.ceil(uv.max(0)).astype(int) + 4, [w, h])
    Hi = np.linalg.inv(np.column_stack([T_board_to_cam[:3, 0], T_board_to_cam[:3, 1], T_board_to_cam[:3, 3]]))
    values = np.array([0.0, 0.88, 0.08], np.float32)  # off-card placeholder, white, black

    centre = ray_grid[1 + y0 : 1 + y1, 1 + x0 : 1 + x1]
    cls = _board_class(Hi, board, centre[..., 0], centre[..., 1])
    bgb = bg[y0:y1, x0:x1]
    patch = np.where(cls == 0, bgb, values[cls])
    edge = maximum_filter(cls, size=3) != minimum_filter(cls, size=3)
    ey, ex = np.nonzero(edge)
    if len(ey):
        gy, gx = ey + y0 + 1, ex + x0 + 1  # grid indices of the edge pixels
        acc = np.zeros(len(ey))
        offs = (np.arange(supersample) + 0.5) / supersample - 0.5
        for dv in offs:
            for du in offs:
                su, sv = int(np.sign(du)), int(np.sign(dv))
                a, b = abs(du), abs(dv)
                r = (
                    (1 - a) * (1 - b) * ray_grid[gy, gx]
                    + a * (1 - b) * ray_grid[gy, gx + su]
                    + (1 - a) * b * ray_grid[gy + sv, gx]
                    + a * b * ray_grid[gy + sv, gx + su]
                )
                c = _board_class(Hi, board, r[:, 0], r[:, 1])
                acc += np.where(c == 0, bgb[ey, ex], values[c])
        patch[ey, ex] = acc / supersample**2
    # Uneven endoscope lighting; optics blur (only the card needs it: the rest is smooth); sensor noise.
    img = bg * vignette
    img[y0:y1, x0:x1] = patch * vignette[y0:y1, x0:x1]
    bx0, by0, bx1, by1 = max(x0 - 4, 0), max(y0 - 4, 0), min(x1 + 4, w), min(y1 + 4, h)
    img[by0:by1, bx0:bx1] = cv2.GaussianBlur(img[by0:by1, bx0:bx1], (0, 0), 0.5)
    img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(0.008)
    g8 = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    return np.repeat(g8[..., None], 3, axis=2)


def render_calibration_views(
    calib: StereoCalibration, board: Board, n: int, rng: np.random.Generator, ray_grids: dict
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """*n* stereo pairs; returns ``(poses T_board_to_left, left images, right images)``.

    *ray_grids* maps ``"left"``/``"right"`` to :func:`~ralpmr.phantom.camera.pixel_ray_grid` with border 1.
    """
    poses = sample_board_poses(calib, board, n, rng)
    T_lr = calib.T_left_to_right
    lefts, rights = [], []
    for T in poses:
        lefts.append(render_board_view(T, calib.left, calib.image_size, ray_grids["left"], board, rng))
        rights.append(render_board_view(T_lr @ T, calib.right, calib.image_size, ray_grids["right"], board, rng))
    return poses, lefts, rights
