"""``ralpmr calibrate-robot``: robot-to-camera ("slave") calibration by probing or from video."""

from __future__ import annotations

import argparse
import sys

from . import number_type, output_option
from .calibrate import board_type, square_mm_type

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
    output_option(p, "robot_calibration.json")
    p.add_argument(
        "--robot-units",
        choices=("mm", "m", "cm"),
        default="mm",
        help="units of the robot_x/y/z columns (dVRK reports metres; default: %(default)s)",
    )
    p.add_argument(
        "--outliers",
        choices=("ransac", "loo", "none"),
        default="ransac",
        help="how pairs with a bad touch or pick are found (default: %(default)s)",
    )
    p.add_argument("--calibration", metavar="C", help="stereo calibration (calibration.json or ROS YAML pair)")


VIDEO_EXAMPLE = (
    "example: ralpmr calibrate-robot video TOOL.csv --calibration calibration.json --robot-units m "
    "-o robot_calibration.json"
)


def add_parser(sub, parent) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "calibrate-robot",
        parents=[parent],
        help=HELP,
        description=DESCRIPTION,
        epilog=VIDEO_EXAMPLE,
    )
    modes = p.add_subparsers(dest="robot_mode", metavar="<mode>", required=True)

    probe = modes.add_parser(
        "probe",
        parents=[parent],
        help="tool tip touching known board corners",
        description=(
            "Probing calibration. PROBES.csv has robot_x, robot_y, robot_z (tip in the robot frame) and either "
            "board_x, board_y, board_z (mm, board frame: origin at the first inner corner, x along the columns, "
            "y along the rows) or board_col, board_row (corner indices, with --square-mm); optional view (the board "
            "placement, 0, 1, ...) and label. Without a board pose only T_robot_to_board is written."
        ),
        epilog=(
            "example: ralpmr calibrate-robot probe PROBES.csv --board-image left_00.png --calibration "
            "calibration.json --board 9x6 --square-mm 5 --robot-units m -o robot_calibration.json"
        ),
    )
    probe.add_argument("probes", metavar="PROBES.csv", help="one row per touched corner")
    pose = probe.add_mutually_exclusive_group()
    pose.add_argument(
        "--board-image",
        metavar="IMG",
        action="append",
        help="left-camera image of the board in view 0 (repeat for views 1, 2, ...); "
        "needs --calibration, --board, --square-mm",
    )
    pose.add_argument(
        "--board-pose",
        metavar="POSE.json",
        help='JSON {"T_board_to_camera": 4x4} or {"T_board_to_camera": {"0": 4x4, "1": ...}} per view',
    )
    probe.add_argument("--board", type=board_type, metavar="COLSxROWS", help="inner corners of the board, e.g. 9x6")
    probe.add_argument("--square-mm", metavar="S", type=square_mm_type, help="checkerboard square size in mm")
    # --square-mm's old name, hidden: existing scripts keep working
    probe.add_argument("--square", dest="square_mm", type=square_mm_type, help=argparse.SUPPRESS)
    _common(probe)
    probe.set_defaults(func=run, prog=probe.prog)  # errors name the mode, as argparse's do

    video = modes.add_parser(
        "video",
        parents=[parent],
        help="a tool point triangulated from stereo views in several poses",
        description=(
            "Video-based calibration. TOOL.csv has robot_x, robot_y, robot_z (the tool point in the robot frame) and "
            "either left_u, left_v, right_u, right_v (the point picked in both images; needs --calibration) or "
            "cam_x, cam_y, cam_z (already in the left camera frame, mm); optional label."
        ),
        epilog=VIDEO_EXAMPLE,
    )
    video.add_argument("tool", metavar="TOOL.csv", help="one row per pose of the instrument")
    video.add_argument(
        "--max-reprojection",
        metavar="PX",
        type=number_type(float, above=0),
        default=None,
        help="largest accepted reprojection error of a picked pair (default: 4 px)",
    )
    _common(video)
    video.set_defaults(func=run, prog=video.prog)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..pipeline.calibrate_robot import (
        board_image_needs,
        calibrate_robot_probe,
        calibrate_robot_video,
        write_robot_calibration,
    )
    from . import check_output_file, usage_error

    check_output_file(args.output)
    common = {"calibration": args.calibration, "robot_units": args.robot_units, "outliers": args.outliers}
    probe_images = args.robot_mode == "probe" and args.board_image
    missing = board_image_needs(args.calibration, args.board, args.square_mm) if probe_images else []
    if missing:  # options that go together: a usage error (2), as argparse's are, not bad input (1)
        return usage_error(args, f"--board-image needs {', '.join(missing)}")
    if args.robot_mode == "probe":
        result = calibrate_robot_probe(
            args.probes,
            board_images=args.board_image,
            board_pose=args.board_pose,
            board=args.board,
            square_mm=args.square_mm,
            **common,
        )
    else:
        result = calibrate_robot_video(args.tool, max_reprojection_px=args.max_reprojection, **common)
    write_robot_calibration(result, args.output)
    if result["status"] != "ok":
        print(
            f"{args.prog}: calibration failed: {result['reason']} (written to {args.output})",
            file=sys.stderr,
        )
        return 3
    return 0
