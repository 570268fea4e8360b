"""Robot-to-camera ("slave") calibration of a surgical robot's instrument arm (``docs/landmarks.md``).

Two routes, after the first da Vinci AR paper (``000_*``, section 3.2): *probing*, the closed
tip touching known inner corners of the calibration board (robot frame ↔ board frame, then the
board's pose in the left camera; the board may move between views), and *video*, a point on the
instrument picked in both images in several poses (robot frame ↔ triangulated camera points).
Both fit :func:`ralpmr.register.points.register_points` with outlier detection.  The transform
holds while the endoscope does not move relative to the robot base.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputDataError
from ..io.calibration import StereoCalibration
from ..register.points import check_configuration, check_units, register_points
from ..transforms import apply_transform, invert_transform, make_transform, transform_to_list

#: Robot position units understood by :func:`robot_units_scale`.
ROBOT_UNITS = {"mm": 1.0, "m": 1000.0, "cm": 10.0}


def robot_units_scale(units: str) -> float:
    """Factor taking robot positions in *units* to mm."""
    try:
        return ROBOT_UNITS[units]
    except KeyError:
        raise InputDataError(f"robot units must be one of {', '.join(ROBOT_UNITS)}, not {units!r}") from None


def board_corner_positions(inner_corners: tuple[int, int], square_mm: float) -> np.ndarray:
    """Inner-corner positions in the board frame (mm), in OpenCV's detection order.

    Corner ``k`` is at ``((k % cols) · s, (k // cols) · s, 0)``
    (:func:`ralpmr.stereo.calibrate.board_object_points` as float64).
    """
    from ..stereo.calibrate import board_object_points

    return np.asarray(
        board_object_points((int(inner_corners[0]), int(inner_corners[1])), float(square_mm)), dtype=float
    )


@dataclass
class BoardPose:
    """Pose of the calibration board seen in one image.

    Attributes
    ----------
    T_board_to_camera, reprojection_rms_px
        Board frame mm → left camera mm, and the RMS reprojection error of the corners.
    origin_px
        Pixel of the board-frame origin (check it is the corner probed as (0, 0)).
    origin_by_colour
        The origin is the end whose outer corner square is black; False for boards whose ends look
        alike (cols + rows even): there the first row of corners runs left to right in the image.
    """

    T_board_to_camera: np.ndarray
    reprojection_rms_px: float
    origin_px: tuple[float, float]
    origin_by_colour: bool = True


def _board_origin(img, corners, pose, pattern, square_mm: float, solve, intrinsics):
    """The corners and pose ``(rvec, tvec, rms)`` with the origin at the board's black-cornered end,
    and whether the ends look alike (then the image rule of :mod:`ralpmr.stereo.calibrate`).
    """
    import cv2

    h, w = img.shape
    K, dist = intrinsics
    rvec, tvec, rms = pose
    ambiguous = (pattern[0] + pattern[1]) % 2 == 0
    if ambiguous:
        row = corners[pattern[0] - 1] - corners[0]
        if (row[0] < 0) if abs(row[0]) >= abs(row[1]) else (row[1] < 0):
            corners = corners[::-1].copy()
            rvec, tvec, rms = solve(corners)
    else:
        s = float(square_mm)
        offsets = np.array([[-0.25, -0.25], [-0.25, -0.75], [-0.75, -0.25], [-0.75, -0.75], [-0.5, -0.5]]) * s
        far = np.array([(pattern[0] - 1) * s, (pattern[1] - 1) * s])
        samples = np.vstack([np.c_[offsets, np.zeros(5)], np.c_[far - offsets, np.zeros(5)]])
        px, _ = cv2.projectPoints(samples, rvec, tvec, K, dist)
        px = np.clip(np.round(px.reshape(-1, 2)).astype(int), 0, [w - 1, h - 1])
        values = img[px[:, 1], px[:, 0]].astype(float)
        if values[:5].mean() > values[5:].mean():
            corners = corners[::-1].copy()
            rvec, tvec, rms = solve(corners)
    return corners, (rvec, tvec, rms), ambiguous


def board_pose_from_image(
    image,
    calib: StereoCalibration,
    inner_corners: tuple[int, int],
    square_mm: float,
    *,
    camera: str = "left",
    source: str | None = None,
) -> BoardPose:
    """Detect the checkerboard in an image of the *camera* and estimate its pose in the left camera frame.

    The board frame is :func:`board_corner_positions`'s, origin as :class:`BoardPose` says.

    Parameters
    ----------
    image
        ``(H, W)`` or ``(H, W, 3)`` uint8 image.
    calib
        The stereo calibration (a right image's pose is returned in the left frame).
    inner_corners, square_mm
        ``(cols, rows)`` inner corners and the square side (mm).
    source
        Name of the image file, for messages.

    Raises
    ------
    InputDataError
        Board not found, or the image size differs from the calibration's.
    """
    import cv2

    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        raise InputDataError(f"board image must be 8-bit, got {img.dtype}", path=source)
    h, w = img.shape
    if (w, h) != tuple(calib.image_size):
        raise InputDataError(
            f"board image is {w}x{h} but the calibration is for {calib.image_size[0]}x{calib.image_size[1]}",
            path=source,
        )
    from ..stereo.calibrate import find_board_corners

    pattern = (int(inner_corners[0]), int(inner_corners[1]))
    found = find_board_corners(img, pattern)
    if found is None:
        raise InputDataError(f"no {pattern[0]}x{pattern[1]} inner-corner checkerboard found", path=source)
    obj = board_corner_positions(pattern, square_mm)
    K, dist = (calib.left.K, calib.left.dist) if camera == "left" else (calib.right.K, calib.right.dist)

    def solve(c):
        ok, rvec, tvec = cv2.solvePnP(obj, c, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            raise InputDataError("board pose could not be estimated from the detected corners", path=source)
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
        return rvec, tvec, float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - c) ** 2, axis=1))))

    # The detector's own sub-pixel corners or cornerSubPix's, whichever the pose fits better
    # (cornerSubPix wins on sharp images, loses on blurred endoscope frames).
    candidates = [np.asarray(c, dtype=float).reshape(-1, 2) for c in found]
    fits = [solve(c) for c in candidates]
    best = int(np.argmin([f[2] for f in fits]))
    corners = candidates[best]
    rvec, tvec, rms = fits[best]
    corners, (rvec, tvec, rms), ambiguous = _board_origin(
        img, corners, (rvec, tvec, rms), pattern, square_mm, solve, (K, dist)
    )
    T = make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
    if camera != "left":
        T = invert_transform(calib.T_left_to_right) @ T
    return BoardPose(T, rms, (float(corners[0, 0]), float(corners[0, 1])), not ambiguous)


@dataclass
class RobotCalibration:
    """Result of a slave calibration (``method`` ``"probe"`` or ``"video"``).

    ``T_robot_to_camera`` is None when probing had no board pose; ``T_robot_to_board`` holds the
    probed views' transforms; ``errors_mm`` each pair's distance under the fit, in ``errors_frame``;
    ``inliers`` the pairs used.
    """

    method: str
    T_robot_to_camera: np.ndarray | None
    errors_mm: np.ndarray
    inliers: np.ndarray
    T_robot_to_board: dict = field(default_factory=dict)
    errors_frame: str = "camera"
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def rms_error_mm(self) -> float:
        return float(np.sqrt(np.mean(self.errors_mm[self.inliers] ** 2)))

    def to_dict(self, rows=None, labels=None) -> dict:
        """JSON-ready summary; *rows* (CSV row numbers) name the outliers."""
        n = len(self.errors_mm)
        rows = list(range(n)) if rows is None else [int(r) for r in rows]
        inl = self.errors_mm[self.inliers]
        status, reason = "ok", ""
        if self.inliers.sum() < 3 or self.inliers.mean() < 0.5:
            status, reason = "failed", f"only {int(self.inliers.sum())} of {n} pairs agree with each other"
        return {
            "status": status,
            "reason": reason,
            "method": self.method,
            "T_robot_to_camera": None if self.T_robot_to_camera is None else transform_to_list(self.T_robot_to_camera),
            "T_robot_to_board": {str(k): transform_to_list(v) for k, v in self.T_robot_to_board.items()},
            "n_pairs": n,
            "rows": rows,
            "labels": list(labels) if labels is not None else [""] * n,
            "errors_frame": self.errors_frame,
            "errors_mm": [float(e) for e in self.errors_mm],
            "rms_error_mm": self.rms_error_mm,
            "mean_error_mm": float(np.mean(inl)),
            "max_error_mm": float(np.max(inl)),
            "outliers": [rows[i] for i in np.flatnonzero(~self.inliers)],
            "inlier_fraction": float(self.inliers.mean()),
            "notes": list(self.notes),
            "seconds": self.seconds,
        }


def _calibration(method, reg, T_robot_to_camera, T_robot_to_board, errors_frame, notes, t0) -> RobotCalibration:
    """The :class:`RobotCalibration` of the point registration *reg*."""
    errors, inliers, seconds = reg.residuals_mm, reg.inliers, time.perf_counter() - t0
    return RobotCalibration(
        method, T_robot_to_camera, errors, inliers, T_robot_to_board, errors_frame, notes + reg.notes, seconds
    )


def _views_array(views, n: int) -> np.ndarray:
    if views is None:
        return np.zeros(n, dtype=int)
    v = np.asarray(views).ravel()
    if len(v) != n:
        raise InputDataError(f"{len(v)} view numbers for {n} probed points")
    if not np.all(np.isfinite(v.astype(float))) or not np.all(v.astype(float) == np.round(v.astype(float))):
        raise InputDataError("view numbers must be whole numbers")
    return v.astype(int)


def _board_to_camera_points(board: np.ndarray, v: np.ndarray, board_to_camera, path) -> np.ndarray:
    """The probed corners in the left camera frame, each view through its own board pose."""
    poses = (
        {0: board_to_camera}
        if isinstance(board_to_camera, np.ndarray) or not isinstance(board_to_camera, dict)
        else {int(k): val for k, val in board_to_camera.items()}
    )
    cam = np.empty_like(board)
    for view in np.unique(v):
        if int(view) not in poses:
            raise InputDataError(f"no board pose for view {view}", path=path)
        T = np.asarray(poses[int(view)], dtype=float)
        if T.shape != (4, 4):
            raise InputDataError(f"board pose of view {view} is not 4x4", path=path)
        cam[v == view] = apply_transform(T, board[v == view])
    return cam


def calibrate_probing(
    tip_robot, corner_board, *, board_to_camera=None, views=None, outliers: str = "ransac", path=None
) -> RobotCalibration:
    """Probing slave calibration.

    Parameters
    ----------
    tip_robot, corner_board
        ``(N, 3)`` tool-tip positions in the robot frame and the touched corners in the board frame (mm).
    board_to_camera
        ``T_board_to_camera`` (4x4) or ``{view: 4x4}``; None to fit only ``T_robot_to_board``.
    views
        ``(N,)`` view of each touch (the board moved between views), or None for one view.
    outliers, path
        As for :func:`~ralpmr.register.points.register_points`; the source file, for messages.

    Returns
    -------
    RobotCalibration
        ``T_robot_to_board`` per view with ≥ 3 non-collinear touches, and ``T_robot_to_camera``
        fitted to all touches mapped into the camera.
    """
    t0 = time.perf_counter()
    robot = np.asarray(tip_robot, dtype=float).reshape(-1, 3)
    board = np.asarray(corner_board, dtype=float).reshape(-1, 3)
    if robot.shape != board.shape:
        raise InputDataError(f"{len(robot)} robot positions but {len(board)} board corners", path=path)
    v = _views_array(views, len(robot))
    check_configuration(robot, "robot tip positions", path=path)
    check_units(robot, board, "robot", "board", path=path)
    notes: list[str] = []
    per_view: dict = {}
    for view in np.unique(v):
        sel = v == view
        try:
            check_configuration(board[sel], f"view {view} corners")
        except InputDataError as exc:
            notes.append(f"no T_robot_to_board for view {view}: {exc}")
            continue
        per_view[int(view)] = register_points(robot[sel], board[sel], outliers=outliers)
    if board_to_camera is None:
        if len(np.unique(v)) != 1:
            raise InputDataError(
                "the board moved between views, so each view needs its board pose "
                "to combine them (give board_to_camera)",
                path=path,
            )
        if not per_view:
            check_configuration(board, "probed corners", path=path)
        ((view, reg),) = per_view.items()
        return _calibration("probe", reg, None, {view: reg.T}, "board", notes, t0)
    cam = _board_to_camera_points(board, v, board_to_camera, path)
    check_configuration(cam, "probed corners", path=path)
    check_units(robot, cam, "robot", "board", path=path)
    reg = register_points(robot, cam, outliers=outliers)
    return _calibration("probe", reg, reg.T, {k: r.T for k, r in per_view.items()}, "camera", notes, t0)


def calibrate_video(tip_robot, tip_camera, *, outliers: str = "ransac", path=None) -> RobotCalibration:
    """Video-based slave calibration: ``(N, 3)`` tool-point positions in the robot frame and the same
    point triangulated into the left camera (:func:`ralpmr.stereo.triangulation.triangulate_pixels`).
    """
    t0 = time.perf_counter()
    robot = np.asarray(tip_robot, dtype=float).reshape(-1, 3)
    cam = np.asarray(tip_camera, dtype=float).reshape(-1, 3)
    check_configuration(robot, "robot positions", path=path)
    check_configuration(cam, "camera points", path=path)
    check_units(robot, cam, "robot", "camera", path=path)
    reg = register_points(robot, cam, outliers=outliers)
    return _calibration("video", reg, reg.T, {}, "camera", [], t0)
