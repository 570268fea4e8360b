"""``ralpmr reconstruct``: stereo surface reconstruction of one capture."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import number_type

HELP = "reconstruct the surface seen by a stereo pair (points.ply, surface.glb, reconstruction.json)"


def add_parser(sub, parent) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "reconstruct",
        parents=[parent],
        help=HELP,
        description=(
            "Stereo reconstruction as in the RALP paper: rectify, semi-global block matching "
            "(disparity range [-160, 160] px by default), every Nth pixel (default 5) reprojected "
            "into the left, unrectified camera frame (mm), depth threshold, DBSCAN noise removal, "
            "image-space Delaunay mesh without too long or too thin triangles, textured with the "
            "left image. Writes OUT/points.ply, OUT/surface.glb (unlit textured mesh) and "
            "OUT/reconstruction.json (counts, seconds per step, valid fraction, warnings), all at once: "
            "a failure leaves no OUT, and an existing OUT is replaced only with --force. Blank, "
            "saturated or smeared images still give a result, with a warning in the JSON."
        ),
        epilog=(
            "example: ralpmr reconstruct --left intraop/left.png --right intraop/right.png "
            "--calibration calibration.json -o recon/"
        ),
    )
    p.add_argument("--left", required=True, metavar="L", help="left image (PNG/JPEG/BMP)")
    p.add_argument("--right", required=True, metavar="R", help="right image")
    p.add_argument(
        "--calibration",
        required=True,
        metavar="C",
        help="calibration.json, or a folder / left.yaml of ROS camera_info files",
    )
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="output folder, created complete or not at all")
    p.add_argument(
        "--force", action="store_true", help="replace an existing OUT that holds only an earlier reconstruction"
    )
    p.add_argument("--mask", metavar="MASK", help="optional left-image mask; only non-zero pixels are reconstructed")
    _add_reconstruction_options(p.add_argument_group("reconstruction"))
    p.set_defaults(func=run)
    return p


def _add_reconstruction_options(g) -> None:
    """The ``reconstruction`` option group: grid, SGBM and clean-up settings."""
    g.add_argument(
        "--step",
        type=number_type(int, at_least=1),
        default=5,
        metavar="N",
        help="reconstruct every Nth pixel (default: %(default)s)",
    )
    g.add_argument(
        "--max-points",
        type=number_type(int, at_least=0),
        default=40_000,
        metavar="N",
        help="coarsen the grid if it would give more points (default: %(default)s; 0 = no limit)",
    )
    g.add_argument(
        "--min-disparity",
        type=int,
        default=-160,
        metavar="D",
        help="smallest disparity searched, full-resolution px (default: %(default)s)",
    )
    g.add_argument(
        "--max-disparity", type=int, default=160, metavar="D", help="largest disparity searched (default: %(default)s)"
    )
    g.add_argument(
        "--scale",
        type=number_type(float, at_least=0.05, at_most=1),
        default=0.5,
        metavar="S",
        help="resolution SGBM runs at, 1 = full (default: %(default)s)",
    )
    g.add_argument(
        "--block-size",
        type=number_type(int, at_least=1, odd=True),
        default=5,
        metavar="B",
        help="SGBM block size, odd (default: %(default)s)",
    )
    g.add_argument(
        "--sgbm-mode",
        choices=("sgbm", "sgbm_3way", "hh", "hh4"),
        default="sgbm_3way",
        help="SGBM variant (default: %(default)s)",
    )
    g.add_argument(
        "--uniqueness",
        type=number_type(int, at_least=0, at_most=100),
        default=10,
        metavar="U",
        help="SGBM uniqueness ratio, %% (default: %(default)s)",
    )
    g.add_argument(
        "--full-range",
        action="store_true",
        help="search the whole disparity range instead of the span a coarse pass finds",
    )
    g.add_argument(
        "--max-depth-mm",
        type=number_type(float, above=0),
        default=250.0,
        metavar="Z",
        help="drop points farther than this (default: %(default)s)",
    )
    g.add_argument(
        "--max-edge-mm",
        type=number_type(float, above=0),
        default=None,
        metavar="E",
        help="drop mesh triangles with a longer edge (default: 4x the median edge)",
    )


def _replaces_output(out: Path, force: bool) -> bool:
    """Whether OUT is to be replaced; refuses (one line) before any work where it must not be."""
    from ..errors import RalpmrError
    from ..pipeline.write import RECONSTRUCTION_FILES

    if not out.exists():
        return False
    if not out.is_dir():
        raise RalpmrError("exists and is not a folder", path=out)
    names = {p.name for p in out.iterdir()}
    if names and not force:
        raise RalpmrError("already exists and is not empty (use --force to replace it)", path=out)
    others = sorted(names - set(RECONSTRUCTION_FILES))
    if others:
        raise RalpmrError(f"holds files reconstruct did not write ({', '.join(others[:3])}); not replaced", path=out)
    return True


def run(args) -> int:
    from ..errors import RalpmrError
    from ..io.calibration import load_calibration
    from ..io.images import check_image_size, load_stereo_pair, read_image_rgb
    from ..pipeline.write import write_reconstruction
    from ..stereo.reconstruct import ReconstructionParams, reconstruct_stereo
    from . import image_quality_lines, usage_error

    if args.max_disparity <= args.min_disparity:  # two options that disagree: a usage error, as argparse's are
        why = f"--max-disparity ({args.max_disparity}) must be above --min-disparity ({args.min_disparity})"
        return usage_error(args, why)
    replace = _replaces_output(Path(args.output), args.force)
    calib = load_calibration(args.calibration)
    left, right = load_stereo_pair(args.left, args.right, calib)
    mask = read_image_rgb(args.mask)[..., 0] if args.mask else None
    if mask is not None:
        check_image_size(mask, calib, args.mask)  # here, where the file's name is known
    try:
        params = ReconstructionParams(
            step=args.step, max_points=args.max_points or None, adaptive_range=not args.full_range
        )
        sg = params.sgbm
        sg.min_disparity = args.min_disparity
        sg.num_disparities = args.max_disparity - args.min_disparity
        sg.scale, sg.block_size, sg.mode, sg.uniqueness_ratio = (
            args.scale,
            args.block_size,
            args.sgbm_mode,
            args.uniqueness,
        )
        sg.__post_init__()
        params.cleanup.max_depth_mm = args.max_depth_mm
        params.mesh.max_edge_mm = args.max_edge_mm
    except ValueError as exc:
        raise RalpmrError(str(exc)) from None
    rec = reconstruct_stereo(left, right, calib, params, mask=mask)
    inputs = {"left": args.left, "right": args.right, "calibration": args.calibration}
    write_reconstruction(
        args.output,
        rec,
        left,
        # absolute: `ralpmr register --points` segments this left image, run from wherever
        extra={"inputs": {k: str(Path(v).resolve()) for k, v in inputs.items()}},
        replace=replace,
    )
    if not args.quiet:
        print(
            f"{len(rec.points)} points, {len(rec.faces)} triangles, valid fraction {rec.valid_fraction:.2f}, "
            f"{rec.timings_s['total']:.2f} s -> {args.output}"
        )
        step_used = rec.counts.get("step_px", args.step)
        # a --step asked for and not given is said; the default's coarsening (documented) only with -v
        if step_used > args.step and (args.step != ReconstructionParams().step or args.verbose):
            print(
                f"grid step {step_used} px instead of --step {args.step}: more than --max-points {args.max_points} "
                "points would have matched (--max-points 0: no limit)"
            )
    if rec.warnings:
        for line in image_quality_lines(rec.quality, {"left": args.left, "right": args.right}):
            print(f"ralpmr reconstruct: warning: {line}", file=sys.stderr)
        print(f"ralpmr reconstruct: warning: {', '.join(rec.warnings)}", file=sys.stderr)
    return 0
