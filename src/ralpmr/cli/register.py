"""``ralpmr register``: MRI prostate → camera registration, automatic or from landmarks."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import number_type, output_option

HELP = "register the case's pre-op prostate to stereo points (automatic) or to picked landmarks"


def add_parser(sub, parent) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "register",
        parents=[parent],
        help=HELP,
        description=(
            "Find T_mri_to_camera (DICOM patient LPS mm → left camera mm). Automatic mode "
            "(--points) registers the pre-op prostate surface to a reconstruction's points with "
            "fuzzy correspondences, started from the RALP view prior. Landmark mode (--landmarks) "
            "fits paired points (see docs/landmarks.md for the CSV columns). Writes registration.json. "
            "The automatic mode segments the left image the points were reconstructed from (--left, "
            "or the one `ralpmr reconstruct` recorded beside them) and masks instruments, fat and the "
            "tissue they deform as `ralpmr capture` does, so its status covers a surgical view. With "
            "no such image (or --unmasked, --similarity) it fits every point, and its status does not "
            "cover a view with instruments. An existing output is replaced only with --force."
        ),
        epilog=(
            "example: ralpmr reconstruct --left case/intraop/left.png --right case/intraop/right.png "
            "--calibration case/calibration.json -o recon && ralpmr register case --points recon/points.ply "
            "-o registration.json"
        ),
    )
    p.add_argument("case", metavar="CASE", help="case folder with preop/ (run `ralpmr preop CASE` first)")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument(
        "--points",
        metavar="POINTS.ply",
        help="stereo points in the left camera frame (mm), as `ralpmr reconstruct` writes them",
    )
    mode.add_argument("--landmarks", metavar="PAIRS.csv", help="paired MRI / camera-frame (or left/right pixel) points")
    seen = p.add_mutually_exclusive_group()
    seen.add_argument(
        "--left",
        metavar="LEFT.png",
        help="automatic mode: the left image the points were reconstructed from (default: the one "
        "`ralpmr reconstruct` recorded in reconstruction.json beside the points, if it still exists). Segmented as "
        "`ralpmr capture` does it: instruments, fat, specular highlights and the tissue an instrument may deform "
        "are kept out of the fit, the other pre-op structures are context (--context is implied), and the status "
        "covers a surgical view. Each point is placed in the image by the calibration",
    )
    seen.add_argument(
        "--unmasked",
        action="store_true",
        help="automatic mode: fit every point, even when the points' left image is known (no scene "
        "understanding: the status does not cover a view with instruments)",
    )
    p.add_argument("--calibration", metavar="C", help="stereo calibration (default: the case's calibration.json)")
    output_option(p, "registration.json")
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an existing output (and the --nonrigid surface beside it); without it an existing one "
        "is refused before any work",
    )
    p.add_argument("--similarity", action="store_true", help="also estimate an isotropic scale")
    _add_automatic_options(p)
    p.set_defaults(func=run)
    return p


def _add_automatic_options(p: argparse.ArgumentParser) -> None:
    """The options of the automatic mode (--points) alone."""
    p.add_argument(
        "--context",
        action="store_true",
        help="automatic mode: refine the result with the other pre-op structures (bladder, urethra, "
        "bundles) around the gland; halves the rotation error on the phantom, ~0.1 s slower",
    )
    p.add_argument(
        "--nonrigid",
        action="store_true",
        help="automatic mode: after the rigid fit, also fit a small smooth deformation of the prostate "
        "surface (≤ 3 mm, along its normals); the rigid T_mri_to_camera is kept, the deformed "
        "surface is written beside the output as <name>_prostate_nonrigid.ply",
    )
    p.add_argument(
        "--central-fraction",
        type=number_type(float, above=0, at_most=1),
        default=0.4,
        metavar="F",
        help="automatic mode: fit only the points seen in the central F of the image area (1: every point; "
        "default: %(default)s)",
    )


def run(args) -> int:
    from ..case import open_case
    from ..io.atomic import atomic_write_json, refuse_existing
    from . import check_output_file, usage_error

    check_output_file(args.output)
    out = Path(args.output)
    nonrigid_ply = out.with_name(out.stem + "_prostate_nonrigid.ply") if args.points and args.nonrigid else None
    refuse_existing(out, nonrigid_ply, replace=args.force)
    case = open_case(args.case, need=("preop",))
    calib = args.calibration or case.require_calibration()
    if args.points:
        from ..pipeline.register_case import register_case_to_points
        from ..register.options import NonRigidOptions, RegistrationOptions

        # --central-fraction's range is argparse's (a usage error, exit 2): here it is always in (0, 1]
        options = RegistrationOptions(
            central_fraction=args.central_fraction, nonrigid=NonRigidOptions(enabled=args.nonrigid)
        )
        left = _left_image(args)
        if left is not None:
            from ..pipeline.register_case import register_case_to_points_in_view

            if args.similarity:
                return usage_error(args, "--similarity does not go with --left (a surgical view is registered rigidly)")
            result = register_case_to_points_in_view(
                case, Path(args.points), Path(calib), left, options, nonrigid_ply=nonrigid_ply
            )
        else:
            result = register_case_to_points(
                case,
                Path(args.points),
                Path(calib),
                similarity=args.similarity,
                options=options,
                use_context=args.context,
                nonrigid_ply=nonrigid_ply,
            )
    else:
        from ..pipeline.register_case import register_case_from_landmarks

        if args.left or args.unmasked:
            return usage_error(args, "--left and --unmasked are for the automatic mode (--points)")
        result = register_case_from_landmarks(case, Path(args.landmarks), Path(calib), similarity=args.similarity)
    atomic_write_json(args.output, result)
    status = result.get("status", "ok")
    if args.verbose:  # as `capture -v` and `nudge -v`: what came out, not only that it was written
        print(_summary_line(result, args.output))
    if status != "ok":
        print(
            f"ralpmr register: registration failed: {result.get('reason', '')} (written to {args.output})",
            file=sys.stderr,
        )
        return 3
    return 0


def _summary_line(result: dict, output) -> str:
    """``registration ok: mean residual 0.21 mm, ...`` with the figures this mode reports (landmarks: no coverage)."""
    from . import console_number

    tumour = result.get("predicted_tre_mm", result.get("expected_tre_mm_at_tumor"))
    parts = [f"mean residual {console_number(result.get('mean_residual_mm'))} mm"]
    if result.get("coverage") is not None:
        parts.append(f"coverage {console_number(result['coverage'])}")
    if tumour is not None:
        parts.append(f"predicted tumour error {console_number(tumour)} mm")
    return f"registration {result.get('status', 'ok')}: {', '.join(parts)} -> {output}"


def _left_image(args):
    """The image the automatic mode segments: ``--left``, else the one ``reconstruct`` recorded (None: unmasked)."""
    from ..log import get_logger
    from ..pipeline.register_case import recorded_left_image

    if args.left:
        return Path(args.left)
    if args.unmasked or args.similarity:  # a similarity fit is the unmasked one (register_view is rigid)
        return None
    left = recorded_left_image(Path(args.points))
    if left is not None:
        get_logger("register").info("scene understanding on %s (recorded by reconstruct beside the points)", left)
    return left
