"""The robot-to-camera ("slave") calibration job: read the CSVs and images, solve, write the JSON.

:func:`calibrate_robot_probe` (the tool tip touches board corners) and :func:`calibrate_robot_video`
(a tool point picked in both images); the CSV columns are in ``docs/landmarks.md``, the solving
is :mod:`ralpmr.calibrate.robot`'s.
"""

from __future__ import annotations

import time
from functools import partial
from pathlib import Path

import numpy as np

from ..errors import InputDataError
from ..io.atomic import atomic_write_json
from ..io.json import read_json_object
from ..log import get_logger

log = get_logger("calibrate-robot")

ROBOT_COLUMNS = ("robot_x", "robot_y", "robot_z")


def _rigid_pose(rows, key, path) -> np.ndarray:
    from ..transforms import rigid_transform_from_list

    if not str(key).isdigit():
        raise InputDataError(f"T_board_to_camera[{key!r}]: views are keyed by number (0, 1, ...)", path=path)
    try:
        return rigid_transform_from_list(rows, f"T_board_to_camera for view {key}")
    except ValueError as exc:
        raise InputDataError(str(exc), path=path) from None


def read_board_pose(path) -> dict[int, np.ndarray]:
    """``{view: T_board_to_camera}`` from ``{"T_board_to_camera": 4x4}`` or ``{... : {"0": 4x4, ...}}``."""
    d = read_json_object(Path(path), missing="board pose file not found")
    if "T_board_to_camera" not in d:
        raise InputDataError('expected a JSON object with "T_board_to_camera"', path=path)
    val = d["T_board_to_camera"]
    items = val.items() if isinstance(val, dict) else [("0", val)]
    return {int(k): _rigid_pose(rows, k, path) for k, rows in items}


def _read_rows(csv_path, optional: tuple[str, ...], robot_units: str):
    """``(table, robot points in mm)`` of a calibration CSV; InputDataError for one without rows."""
    from ..calibrate.robot import robot_units_scale
    from ..io.point_table import read_point_table, require_complete

    table = read_point_table(csv_path, required=ROBOT_COLUMNS, optional=optional)
    if len(table) == 0:
        raise InputDataError("CSV has a header but no rows", path=table.path)
    return table, require_complete(table, ROBOT_COLUMNS, "robot") * robot_units_scale(robot_units)


def _solved(solve, table, robot_units: str, t0: float, **more) -> dict:
    """``solve(path=CSV)``'s calibration as ``robot_calibration.json``; a units mix-up gets a ``--robot-units`` hint."""
    try:
        cal = solve(path=table.path)
    except InputDataError as exc:
        if "mixed units" not in str(exc) or "robot" not in str(exc):
            raise
        alt = "m" if robot_units == "mm" else "mm"
        raise InputDataError(f"{exc} (robot positions read as {robot_units}; try --robot-units {alt})") from None
    result = cal.to_dict(table.rows, table.labels)
    return {**result, **more, "robot_units_in": robot_units, "seconds": time.perf_counter() - t0}


def _board_points(table, square_mm: float | None) -> np.ndarray:
    """Board-frame corner positions (mm) of the probe rows."""
    from ..io.point_table import require_complete

    if table.has(("board_x", "board_y")):
        if "board_z" not in table.columns:
            table.columns["board_z"] = np.zeros(len(table))
        return require_complete(table, ("board_x", "board_y", "board_z"), "board")
    if not table.has(("board_col", "board_row")):
        raise InputDataError("CSV needs board_x, board_y[, board_z] (mm) or board_col, board_row", path=table.path)
    if square_mm is None:
        raise InputDataError("board_col/board_row need --square-mm (the square side in mm)", path=table.path)
    idx = _whole_numbers(table, ("board_col", "board_row"), "board corner")
    return np.c_[idx * square_mm, np.zeros(len(idx))]


def _whole_numbers(table, names: tuple[str, ...], what: str) -> np.ndarray:
    """The *names* columns of every row as whole numbers ≥ 0; InputDataError naming the first row that is not."""
    from ..io.point_table import require_complete

    values = require_complete(table, names, what)
    bad = np.flatnonzero(np.any((values != np.round(values)) | (values < 0), axis=1))
    if len(bad):
        raise InputDataError(
            f"{table.row_name(int(bad[0]))}: {'/'.join(names)} must be whole numbers ≥ 0", path=table.path
        )
    return values.astype(int)


def board_image_needs(calibration, board, square_mm) -> list[str]:
    """The options that finding the board's pose in ``--board-image`` needs and were not given."""
    wanted = {"--calibration C": calibration, "--board COLSxROWS": board, "--square-mm S": square_mm}
    return [flag for flag, value in wanted.items() if value is None or value == ""]


def board_poses_from_images(images, calibration, board: str | tuple[int, int] | None, square_mm: float | None):
    """``({view: T_board_to_camera}, {view: what was found})`` from left-camera board images, view 0, 1, …"""
    from ..calibrate.robot import board_pose_from_image
    from ..io.calibration import load_calibration
    from ..io.images import read_image_gray
    from ..stereo.calibrate import parse_board

    missing = board_image_needs(calibration, board, square_mm)
    if missing:
        raise InputDataError(f"--board-image needs {', '.join(missing)} to find the board's pose")
    assert square_mm is not None  # (for the type checker: board_image_needs names it when it is None)
    cols_rows = parse_board(board)
    calib = load_calibration(calibration)
    poses, info = {}, {}
    for view, img_path in enumerate(images):
        img = read_image_gray(img_path)
        bp = board_pose_from_image(img, calib, cols_rows, square_mm, source=img_path)
        poses[view] = bp.T_board_to_camera
        info[str(view)] = {
            "T_board_to_camera": bp.T_board_to_camera.tolist(),
            "reprojection_rms_px": bp.reprojection_rms_px,
            "origin_px": list(bp.origin_px),
            "image": str(img_path),
        }
    return poses, info


def calibrate_robot_probe(
    probes_csv,
    *,
    board_images=None,
    board_pose=None,
    board: str | tuple[int, int] | None = None,
    square_mm: float | None = None,
    calibration=None,
    robot_units: str = "mm",
    outliers: str = "ransac",
) -> dict:
    """Probing calibration from ``PROBES.csv``; the ``robot_calibration.json`` content.

    Without a board pose (*board_images* or *board_pose*) only ``T_robot_to_board`` is found.
    """
    from ..calibrate.robot import calibrate_probing

    t0 = time.perf_counter()
    optional = ("board_x", "board_y", "board_z", "board_col", "board_row", "view")
    table, robot = _read_rows(probes_csv, optional, robot_units)
    board_mm = _board_points(table, square_mm)
    views = _whole_numbers(table, ("view",), "view")[:, 0] if "view" in table.columns else None
    poses, pose_info = None, {}
    if board_pose:
        poses = read_board_pose(board_pose)
        pose_info = {str(k): {"T_board_to_camera": T.tolist(), "source": "board pose file"} for k, T in poses.items()}
    elif board_images:
        poses, pose_info = board_poses_from_images(board_images, calibration, board, square_mm)
    solve = partial(calibrate_probing, robot, board_mm, board_to_camera=poses, views=views, outliers=outliers)
    return _solved(solve, table, robot_units, t0, board_poses=pose_info)


def _camera_points(table, calibration, max_reprojection_px: float | None):
    """Left-camera points (mm) of the rows and the reprojection error of the picked pixel pairs."""
    from ..io.calibration import load_calibration
    from ..io.point_table import CAMERA_COLUMNS, PIXEL_COLUMNS, camera_or_pixel_rows
    from ..stereo.triangulation import MAX_REPROJECTION_PX, pixel_pairs_to_camera

    cam_rows, pix_rows = camera_or_pixel_rows(table)
    cam = np.full((len(table), 3), np.nan)
    reproj = np.full((len(table), 2), np.nan)
    if cam_rows.any():
        cam[cam_rows] = table.stack(CAMERA_COLUMNS)[cam_rows]
    if pix_rows.any():
        if not calibration:
            raise InputDataError("rows give left/right pixels, so --calibration C is needed", path=table.path)
        calib = load_calibration(calibration)
        max_px = MAX_REPROJECTION_PX if max_reprojection_px is None else max_reprojection_px
        pts, rp = pixel_pairs_to_camera(
            calib, table.stack(PIXEL_COLUMNS)[pix_rows], table, np.flatnonzero(pix_rows), max_reprojection_px=max_px
        )
        cam[pix_rows], reproj[pix_rows] = pts, rp
    return cam, reproj


def calibrate_robot_video(
    tool_csv,
    *,
    calibration=None,
    robot_units: str = "mm",
    outliers: str = "ransac",
    max_reprojection_px: float | None = None,
) -> dict:
    """Video-based calibration from ``TOOL.csv``; the ``robot_calibration.json`` content."""
    from ..calibrate.robot import calibrate_video
    from ..io.point_table import CAMERA_COLUMNS, PIXEL_COLUMNS

    t0 = time.perf_counter()
    table, robot = _read_rows(tool_csv, CAMERA_COLUMNS + PIXEL_COLUMNS, robot_units)
    cam, reproj = _camera_points(table, calibration, max_reprojection_px)
    reprojection = [None if not np.isfinite(r[0]) else [float(r[0]), float(r[1])] for r in reproj]
    solve = partial(calibrate_video, robot, cam, outliers=outliers)
    return _solved(solve, table, robot_units, t0, reprojection_px=reprojection, camera_points_mm=cam.tolist())


def write_robot_calibration(result: dict, output) -> Path:
    """Write the calibration JSON atomically and log its summary line."""
    path = atomic_write_json(output, result)
    what = [result[k] for k in ("method", "n_pairs", "rms_error_mm", "errors_frame")] + [result["outliers"] or "none"]
    log.info("%s calibration: %d pairs, rms error %.2f mm (%s frame), outliers %s -> %s", *what, output)
    return path
