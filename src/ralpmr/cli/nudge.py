"""``ralpmr nudge``: the surgeon's manual correction of a capture's registration."""

from __future__ import annotations

import argparse
import math

from . import number_type

HELP = "manually correct a capture's registration (rotate/translate), keeping the history"


def finite_float(text: str) -> float:
    """argparse type of ``--rotate-deg`` / ``--translate-mm``: a finite number (nan or inf is a usage error)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def add_parser(sub, parent):
    p = sub.add_parser(
        "nudge",
        parents=[parent],
        help=HELP,
        description=(
            "Rotate (degrees, about the camera x, y, z axes through the registered prostate centre) and "
            "translate (mm, camera axes: x right, y down, z away) the registered pre-op models, then rewrite "
            "the capture's scene.glb and overlay.png. The automatic result is kept (scene_auto.glb, "
            "overlay_auto.png, T_mri_to_camera_auto) and every correction is appended to registration.json's history. "
            "Each correction is one atomic change (a new revision under CAPTURE/revisions/); --revert ENTRY undoes."
        ),
        epilog=(
            "example: ralpmr nudge case 20261218T081838.694Z --rotate-deg 0 0 3 --translate-mm 1 0 0, "
            "then ralpmr nudge case 20261218T081838.694Z --revert 0 to go back to the automatic result"
        ),
    )
    p.add_argument("case", metavar="CASE", help="case folder with captures/")
    p.add_argument("capture", metavar="CAPTURE", help="capture id (folder name under CASE/captures/)")
    p.add_argument(
        "--rotate-deg",
        nargs=3,
        type=finite_float,
        default=[0.0, 0.0, 0.0],
        metavar=("RX", "RY", "RZ"),
        help=(
            "rotation in degrees about the camera's x, then y, then z axis (fixed axes) through the "
            "registered prostate centre (default: none)"
        ),
    )
    p.add_argument(
        "--translate-mm",
        nargs=3,
        type=finite_float,
        default=[0.0, 0.0, 0.0],
        metavar=("TX", "TY", "TZ"),
        help="translation in mm along the camera axes (x right, y down, z away from the camera; default: none)",
    )
    start = p.add_mutually_exclusive_group()
    start.add_argument(
        "--use-registration",
        metavar="registration.json",
        help="start from this transform (e.g. from `ralpmr register --landmarks`)",
    )
    start.add_argument(
        "--from-prior",
        action="store_true",
        help=(
            "start from the scene prior's pose (the RALP view prior's rotation placed on the capture's tissue "
            "points: where the automatic registration started) instead of the current transform; for a failed "
            "capture, whose rejected pose is no start (--rotate-deg/--translate-mm then move it from there)"
        ),
    )
    start.add_argument(
        "--revert",
        type=number_type(int, at_least=0),
        metavar="ENTRY",
        help="undo: restore the transform of history entry ENTRY (0 = automatic) as a new entry",
    )
    p.add_argument("--user", help="who made the correction (default: the login name)")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..pipeline.nudge import nudge_capture, revert_capture
    from . import console_number

    if args.revert is not None:
        reg = revert_capture(args.case, args.capture, args.revert, user=args.user, source="cli")
    else:
        reg = nudge_capture(
            args.case,
            args.capture,
            args.rotate_deg,
            args.translate_mm,
            registration_path=args.use_registration,
            user=args.user,
            source="cli",
            from_prior=args.from_prior,
        )
    if args.verbose:
        print(f"corrected; mean residual {console_number(reg.mean_residual_mm)} mm; {len(reg.history)} history entries")
    return 0
