"""``ralpmr register``: MRI prostate → camera registration, automatic or from landmarks."""

from __future__ import annotations

import argparse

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
            "The automatic mode fits every point it is given: it has no images, so it cannot mask "
            "instruments or fat, and its status does not cover a view with them; for such a view "
            "use `ralpmr capture`, which finds and masks them first."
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
    p.add_argument("--calibration", metavar="C", help="stereo calibration (default: the case's calibration.json)")
    p.add_argument(
        "-o",
        "--output",
        metavar="registration.json",
        default="registration.json",
        help="output JSON (default: %(default)s)",
    )
    p.add_argument("--similarity", action="store_true", help="also estimate an isotropic scale")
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
        type=float,
        default=0.4,
        metavar="F",
        help="automatic mode: use the points seen in the central F of the image area (default: %(default)s)",
    )
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from pathlib import Path

    from ..case import open_case
    from ..io.atomic import atomic_write_json

    case = open_case(args.case, need=("preop",))
    calib = args.calibration or case.require_calibration()
    if args.points:
        from ..errors import RalpmrError
        from ..pipeline.register_case import register_case_to_points
        from ..register.options import NonRigidOptions, RegistrationOptions

        if not 0.0 < args.central_fraction <= 1.0:
            raise RalpmrError(f"--central-fraction must be in (0, 1], got {args.central_fraction}")
        out = Path(args.output)
        result = register_case_to_points(
            case,
            Path(args.points),
            Path(calib),
            similarity=args.similarity,
            options=RegistrationOptions(
                central_fraction=args.central_fraction, nonrigid=NonRigidOptions(enabled=args.nonrigid)
            ),
            use_context=args.context,
            nonrigid_ply=out.with_name(out.stem + "_prostate_nonrigid.ply") if args.nonrigid else None,
        )
    else:
        from ..pipeline.register_case import register_case_from_landmarks

        result = register_case_from_landmarks(case, Path(args.landmarks), Path(calib), similarity=args.similarity)
    atomic_write_json(args.output, result)
    status = result.get("status", "ok")
    if status != "ok":
        import sys

        print(
            f"ralpmr register: registration failed: {result.get('reason', '')} (written to {args.output})",
            file=sys.stderr,
        )
        return 3
    return 0
