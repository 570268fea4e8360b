"""``ralpmr calibrate``: stereo endoscope calibration from checkerboard views."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import number_type, output_option

HELP = "calibrate the stereo endoscope from left/right checkerboard images (Zhang)"


def board_type(text: str) -> tuple[int, int]:
    """argparse type of ``--board`` (here and in ``calibrate-robot``): a bad value is a usage error."""
    from ..errors import InputDataError
    from ..stereo.calibrate import parse_board

    try:
        return parse_board(text)
    except InputDataError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def square_mm_type(text: str) -> float:
    """argparse type of ``--square-mm`` (here and in ``calibrate-robot``): a finite size > 0 mm.

    A negative square would silently turn the board frame by 180° (and a zero one collapse it),
    so it is a usage error rather than a wrong calibration.
    """
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"square size must be a number of mm (got {text!r})") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"square size must be a positive number of mm (got {text!r})")
    return value


def add_parser(sub, parent) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "calibrate",
        parents=[parent],
        help=HELP,
        description=(
            "Calibrate both endoscope cameras and the pair from checkerboard views. IMAGES holds "
            "left*/right* images (left-01.png, right-01.png, ...) or two sub-folders left/ and right/ "
            "with matching names. The board is detected with sub-pixel accuracy; views whose "
            "reprojection error is an outlier are rejected (the reason is printed); each camera is "
            "calibrated with Zhang's method, then the pair. Writes calibration.json (mm, "
            "x_right = R x_left + T) plus ROS camera_info left.yaml / right.yaml beside it, and "
            "prints the RMS errors and the views used and rejected. At least 5 usable pairs are needed. "
            "An existing output is replaced only with --force."
        ),
        epilog="example: ralpmr calibrate calib/ --board 14x10 --square-mm 3 -o case/calibration.json",
    )
    p.add_argument(
        "images", metavar="IMAGES", help="folder of left*/right* checkerboard images (or left/ + right/ sub-folders)"
    )
    p.add_argument(
        "--board", type=board_type, required=True, metavar="COLSxROWS", help="inner corners of the board, e.g. 14x10"
    )
    p.add_argument(
        "--square-mm", type=square_mm_type, required=True, metavar="S", help="checkerboard square size in mm"
    )
    output_option(p, "calibration.json", "output calibration", "; ROS YAMLs go next to it")
    p.add_argument("--report", metavar="REPORT.json", help="also write the full report (per-view errors) as JSON")
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an existing output (calibration.json, the YAMLs beside it, --report); without it an "
        "existing one is refused before any work",
    )
    p.add_argument(
        "--outlier-sigma",
        type=number_type(float, above=0),
        default=4.0,
        metavar="K",
        help="reject views with error > median + K·MAD (default: %(default)s)",
    )
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..io.atomic import atomic_write_json, refuse_existing
    from ..pipeline.calibrate import calibrate_and_save
    from . import check_output_file

    check_output_file(args.output)
    check_output_file(args.report, "--report")
    refuse_existing(args.report, replace=args.force)
    calib, report = calibrate_and_save(
        args.images, args.board, args.square_mm, args.output, replace=args.force, outlier_sigma=args.outlier_sigma
    )
    out = Path(args.output)
    if args.report:
        atomic_write_json(args.report, report)
    if not args.quiet:  # -q: errors (and the warnings below) only, as reconstruct -q
        _print_summary(calib, report, out)

    for warning in report.get("warnings", []):
        print(f"ralpmr calibrate: warning: {out}: {warning}", file=sys.stderr)
    return 0


def _print_summary(calib, report: dict, out) -> None:
    """The RMS errors, intrinsics, the views used and rejected, and the files written."""
    used, rejected = report["views_used"], report["views_rejected"]
    print(
        f"stereo RMS {report['rms_px']:.3f} px (left {report['left_rms_px']:.3f} px, "
        f"right {report['right_rms_px']:.3f} px), "
        f"baseline {report['baseline_mm']:.2f} mm"
    )
    for side, cam in (("left ", calib.left), ("right", calib.right)):
        print(f"{side} fx {cam.K[0, 0]:.1f} fy {cam.K[1, 1]:.1f} cx {cam.K[0, 2]:.1f} cy {cam.K[1, 2]:.1f}")
    print(f"views used ({len(used)}): {', '.join(used)}")
    print(f"views rejected ({len(rejected)})" + (":" if rejected else ""))
    for r in rejected:
        print(f"  {r['view']}: {r['reason']}")
    print(f"wrote {out} and {out.parent / 'left.yaml'}, {out.parent / 'right.yaml'}")
