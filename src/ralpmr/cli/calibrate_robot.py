"""``ralpmr calibrate-robot``: robot-to-camera ("slave") calibration by probing or from video."""

from __future__ import annotations

import argparse

HELP = "robot-to-camera calibration from probed board corners or a tool point seen in stereo"

DESCRIPTION = (
    "Find T_robot_to_camera (robot frame mm -> left camera mm) for an instrument arm. "
    "`probe`: the closed tool tip touches known board corners; robot-frame tip positions paired with "
    "board-frame corners give T_robot_to_board, and with the board's pose in the camera (--board-image "
    "or --board-pose) T_robot_to_camera. `video`: a tool point picked in the left and right images in "
    "several poses is triangulated and paired with its robot-frame positions. Pairs that disagree with "
    "the rest are reported as outliers and left out. CSV columns: see docs/landmarks.md. "
    "The result holds while the endoscope stays where it was relative to the robot."
)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--output", metavar="robot_calibration.json", default="robot_calibration.json",
                   help="output JSON (default: %(default)s)")
    p.add_argument("--robot-units", choices=("mm", "m", "cm"), default="mm",
                   help="units of the robot_x/y/z columns (dVRK reports metres; default: %(default)s)")
    p.add_argument("--outliers", choices=("ransac", "loo", "none"), default="ransac",
                   help="how pairs with a bad touch or pick are found (default: %(default)s)")
    p.add_argument("--calibration", metavar="C", help="stereo calibration (calibration.json or ROS YAML pair)")


def add_parser(sub, parent) -> argparse.ArgumentParser:
    p = sub.add_parser("calibrate-robot", parents=[parent], help=HELP, description=DESCRIPTION)
    modes = p.add_subparsers(dest="robot_mode", metavar="<mode>", required=True)

    probe = modes.add_parser(
        "probe", parents=[parent], help="tool tip touching known board corners",
        description=(
            "Probing calibration. PROBES.csv has robot_x, robot_y, robot_z (tip in the robot frame) and either "
            "board_x, board_y, board_z (mm, board frame: origin at the first inner corner, x along the columns, "
            "y along the rows) or board_col, board_row (corner indices, with --square); optional view (the board "
            "placement, 0, 1, ...) and label. Without a board pose only T_robot_to_board is written."
        ),
    )
    probe.add_argument("probes", metavar="PROBES.csv", help="one row per touched corner")
    pose = probe.add_mutually_exclusive_group()
    pose.add_argument("--board-image", metavar="IMG", action="append",
                      help="left-camera image of the board in view 0 (repeat for views 1, 2, ...); needs --calibration, --board, --square")
    pose.add_argument("--board-pose", metavar="POSE.json",
                      help='JSON {"T_board_to_camera": 4x4} or {"T_board_to_camera": {"0": 4x4, "1": ...}} per view')
    probe.add_argument("--board", metavar="COLSxROWS", help="inner corners of the board, e.g. 9x6")
    probe.add_argument("--square", metavar="MM", type=float, help="square side in mm")
    _common(probe)
    probe.set_defaults(func=run)

    video = modes.add_parser(
        "video", parents=[parent], help="a tool point triangulated from stereo views in several poses",
        description=(
            "Video-based calibration. TOOL.csv has robot_x, robot_y, robot_z (the tool point in the robot frame) and "
            "either left_u, left_v, right_u, right_v (the point picked in both images; needs --calibration) or "
            "cam_x, cam_y, cam_z (already in the left camera frame, mm); optional label."
        ),
    )
    video.add_argument("tool", metavar="TOOL.csv", help="one row per pose of the instrument")
    video.add_argument("--max-reprojection", metavar="PX", type=float, default=None,
                       help="largest accepted reprojection error of a picked pair (default: 4 px)")
    _common(video)
    video.set_defaults(func=run)
    p.set_defaults(func=run)
    return p


def _parse_board(text: str | None):
    from ..errors import InputDataError

    if text is None:
        raise InputDataError("--board COLSxROWS is needed (the board's inner corners, e.g. 9x6)")
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputDataError(f"--board must look like 9x6 (inner corners), not {text!r}") from None
    if cols < 2 or rows < 2:
        raise InputDataError(f"--board {text}: a board needs at least 2x2 inner corners")
    return cols, rows


def _read_board_pose(path: str) -> dict:
    import json
    from pathlib import Path

    import numpy as np

    from ..errors import InputDataError

    try:
        d = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputDataError("board pose file not found", path=path) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputDataError(f"not readable JSON ({exc})", path=path) from None
    if not isinstance(d, dict) or "T_board_to_camera" not in d:
        raise InputDataError('expected a JSON object with "T_board_to_camera"', path=path)
    val = d["T_board_to_camera"]
    items = val.items() if isinstance(val, dict) else [("0", val)]
    poses = {}
    for k, rows in items:
        try:
            T = np.asarray(rows, dtype=float)
            view = int(k)
        except (TypeError, ValueError):
            raise InputDataError(f"T_board_to_camera[{k!r}] is not a 4x4 matrix keyed by view number", path=path) from None
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise InputDataError(f"T_board_to_camera for view {k} must be a finite 4x4 with last row 0 0 0 1", path=path)
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise InputDataError(f"T_board_to_camera for view {k} is not rigid", path=path)
        poses[view] = T
    return poses


def _robot_points(table, scale: float):
    from ..register.landmarks import require_complete

    return require_complete(table, ("robot_x", "robot_y", "robot_z"), "robot") * scale


def _units_hint(exc, units: str):
    from ..errors import InputDataError

    msg = str(exc)
    if "mixed units" in msg and "robot" in msg:
        alt = "m" if units == "mm" else "mm"
        return InputDataError(f"{msg} (robot positions read as {units}; try --robot-units {alt})")
    return exc


def _run_probe(args):
    import numpy as np

    from ..errors import InputDataError
    from ..io.calibration import load_calibration
    from ..register.landmarks import read_point_table, require_complete
    from ..register.robot import board_pose_from_image, calibrate_probing, robot_units_scale

    table = read_point_table(args.probes, required=("robot_x", "robot_y", "robot_z"),
                             optional=("board_x", "board_y", "board_z", "board_col", "board_row", "view"))
    if len(table) == 0:
        raise InputDataError("CSV has a header but no probe rows", path=table.path)
    robot = _robot_points(table, robot_units_scale(args.robot_units))
    if table.has(("board_x", "board_y")):
        if "board_z" not in table.columns:
            table.columns["board_z"] = np.zeros(len(table))
        board = require_complete(table, ("board_x", "board_y", "board_z"), "board")
    elif table.has(("board_col", "board_row")):
        if args.square is None:
            raise InputDataError("board_col/board_row need --square (the square side in mm)", path=table.path)
        idx = require_complete(table, ("board_col", "board_row"), "board corner")
        if not np.all(idx == np.round(idx)) or np.any(idx < 0):
            i = int(np.flatnonzero(np.any((idx != np.round(idx)) | (idx < 0), axis=1))[0])
            raise InputDataError(f"{table.row_name(i)}: board_col/board_row must be whole numbers ≥ 0", path=table.path)
        board = np.c_[idx * args.square, np.zeros(len(idx))]
    else:
        raise InputDataError("CSV needs board_x, board_y[, board_z] (mm) or board_col, board_row", path=table.path)
    views = None
    if "view" in table.columns:
        views = require_complete(table, ("view",), "view")[:, 0]
        if not np.all(views == np.round(views)) or np.any(views < 0):
            raise InputDataError("view must be a whole number ≥ 0 in every row", path=table.path)
        views = views.astype(int)
    poses, pose_info = None, {}
    if args.board_pose:
        poses = _read_board_pose(args.board_pose)
        pose_info = {str(k): {"T_board_to_camera": T.tolist(), "source": "board pose file"} for k, T in poses.items()}
    elif args.board_image:
        import cv2

        if not args.calibration:
            raise InputDataError("--board-image needs --calibration C to find the board's pose")
        cols_rows = _parse_board(args.board)
        if args.square is None:
            raise InputDataError("--board-image needs --square (the square side in mm)")
        calib = load_calibration(args.calibration)
        poses = {}
        for view, img_path in enumerate(args.board_image):
            img = cv2.imread(img_path, cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputDataError("cannot read image", path=img_path)
            bp = board_pose_from_image(img, calib, cols_rows, args.square, source=img_path)
            poses[view] = bp.T_board_to_camera
            pose_info[str(view)] = {"T_board_to_camera": bp.T_board_to_camera.tolist(),
                                    "reprojection_rms_px": bp.reprojection_rms_px,
                                    "origin_px": list(bp.origin_px), "image": str(img_path)}
    try:
        cal = calibrate_probing(robot, board, board_to_camera=poses, views=views, outliers=args.outliers, path=table.path)
    except InputDataError as exc:
        raise _units_hint(exc, args.robot_units) from None
    result = cal.to_dict(table.rows, table.labels)
    result["board_poses"] = pose_info
    return result


def _run_video(args):
    from ..errors import InputDataError
    from ..io.calibration import load_calibration
    from ..register.landmarks import (
        CAMERA_COLUMNS, MAX_REPROJECTION_PX, PIXEL_COLUMNS, camera_or_pixel_rows, pixel_pairs_to_camera,
        read_point_table,
    )
    from ..register.robot import calibrate_video, robot_units_scale

    import numpy as np

    table = read_point_table(args.tool, required=("robot_x", "robot_y", "robot_z"), optional=CAMERA_COLUMNS + PIXEL_COLUMNS)
    if len(table) == 0:
        raise InputDataError("CSV has a header but no rows", path=table.path)
    robot = _robot_points(table, robot_units_scale(args.robot_units))
    cam_rows, pix_rows = camera_or_pixel_rows(table)
    cam = np.full((len(table), 3), np.nan)
    reproj = np.full((len(table), 2), np.nan)
    if cam_rows.any():
        cam[cam_rows] = table.stack(CAMERA_COLUMNS)[cam_rows]
    if pix_rows.any():
        if not args.calibration:
            raise InputDataError("rows give left/right pixels, so --calibration C is needed", path=table.path)
        calib = load_calibration(args.calibration)
        max_px = MAX_REPROJECTION_PX if args.max_reprojection is None else args.max_reprojection
        pts, rp = pixel_pairs_to_camera(calib, table.stack(PIXEL_COLUMNS)[pix_rows], table, np.flatnonzero(pix_rows),
                                        max_reprojection_px=max_px)
        cam[pix_rows], reproj[pix_rows] = pts, rp
    try:
        cal = calibrate_video(robot, cam, outliers=args.outliers, path=table.path)
    except InputDataError as exc:
        raise _units_hint(exc, args.robot_units) from None
    result = cal.to_dict(table.rows, table.labels)
    result["reprojection_px"] = [None if not np.isfinite(r[0]) else [float(r[0]), float(r[1])] for r in reproj]
    result["camera_points_mm"] = cam.tolist()
    return result


def run(args) -> int:
    import sys
    import time

    from ..io.atomic import atomic_write_json
    from ..log import get_logger

    t0 = time.perf_counter()
    result = _run_probe(args) if args.robot_mode == "probe" else _run_video(args)
    result["robot_units_in"] = args.robot_units
    result["seconds"] = time.perf_counter() - t0
    atomic_write_json(args.output, result)
    log = get_logger("cli.calibrate_robot")
    frame = result["errors_frame"]
    log.info("%s calibration: %d pairs, rms error %.2f mm (%s frame), outliers %s -> %s", result["method"],
             result["n_pairs"], result["rms_error_mm"], frame, result["outliers"] or "none", args.output)
    if result["status"] != "ok":
        print(f"ralpmr calibrate-robot: calibration failed: {result['reason']} (written to {args.output})", file=sys.stderr)
        return 3
    return 0
