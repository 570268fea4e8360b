"""``ralpmr preop``: patient-specific 3D models of every contoured structure."""

from __future__ import annotations

import argparse

from . import number_type

#: the pose and ESQ spline parameters of the default hybrid model: the smallest budget (tests/test_preop.py checks it)
MIN_PARAMS = 42

HELP = "fit 3D models (hybrid ESQ+RBF, or Poisson for tubular structures) to the case's MRI contours"


def organ_list(text: str) -> list[str]:
    """``--organs``: comma-separated organ keys, each known (a typo would otherwise be ignored in silence)."""
    import re

    from ..organs import ORGANS, TUMOR_PREFIX

    keys = [o.strip() for o in text.split(",") if o.strip()]
    unknown = [o for o in keys if o not in ORGANS and not re.fullmatch(rf"{TUMOR_PREFIX}\d+", o)]
    if unknown or not keys:
        raise argparse.ArgumentTypeError(
            f"unknown organ {', '.join(repr(o) for o in unknown) or repr(text)} "
            f"(known: {', '.join(ORGANS)}, tumor_1, tumor_2, …)"
        )
    return keys


def add_parser(sub, parent) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "preop",
        parents=[parent],
        help=HELP,
        description=(
            "Read the case's MRI contours — a DICOM MR series with an RTSTRUCT, or a NIfTI label map "
            "(mri/labels.nii[.gz]) — and model each structure: glands, organs and tumours with the hybrid "
            "extended-superquadric + RBF shape model, neurovascular bundles and the urethra (and any organ the "
            "hybrid model can't fit to 0.3 mm) by Poisson reconstruction from the contours. ROI names are "
            "matched to organs case-insensitively (Prostate, Bladder, Rectum, SeminalVesicles, Urethra, "
            'NVB_L/NVB_R, Lesion1 ... and common synonyms); case.json {"roi_map": {"ROI name": "organ"}} '
            "overrides. Writes OUT (default CASE/preop), replaced atomically: models/<organ>.ply (closed "
            "mesh, patient LPS mm), points/<organ>.ply (registration points with outward normals), "
            "preop.json (per organ: method, parameters, fit error to the contour points, seconds; errors of "
            "organs that could not be modelled) and scene.glb (planning scene, prostate as wireframe)."
        ),
        epilog="example: ralpmr phantom /tmp/p --seed 3 && ralpmr preop /tmp/p/case -v",
    )
    p.add_argument("case", metavar="CASE", help="case folder with mri/ (DICOM series + RTSTRUCT, or labels.nii[.gz])")
    p.add_argument(
        "-o",
        "--output",
        metavar="OUT",
        help=(
            "output folder (default: CASE/preop); replaced as a whole, so a folder holding anything "
            "pre-op did not write is refused"
        ),
    )
    p.add_argument(
        "--organs",
        type=organ_list,
        metavar="LIST",
        help="comma-separated organ keys to model (the prostate is always modelled; default: all mapped ROIs)",
    )
    p.add_argument(
        "--max-params",
        type=number_type(int, at_least=MIN_PARAMS),
        metavar="N",
        help="parameter budget per hybrid model (pose + ESQ + RBF); default 258 (RBF levels of 12, 42, 162 centres)",
    )
    p.add_argument(
        "--reuse",
        action="store_true",
        help="keep the existing outputs when they were made by this version from identical inputs",
    )
    p.add_argument("--no-scene", action="store_true", help="don't write scene.glb")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..pipeline.preop import run_preop

    summary = run_preop(
        args.case,
        args.output,
        reuse=args.reuse,
        organs=args.organs,
        hybrid_options=None if args.max_params is None else {"max_params": args.max_params},
        write_scene=not args.no_scene,
    )
    if args.verbose:
        for organ, info in summary["organs"].items():
            e = info["fit_error_mm"]
            n = info["n_params"] if info["n_params"] is not None else "-"
            print(
                f"{organ:18s} {info['method']:8s} params {n!s:>4}  fit error mean {e['mean']:.3f} "
                f"p95 {e['p95']:.3f} max {e['max']:.3f} mm  {info['seconds']:.2f} s"
            )
        if summary.get("cached"):
            print("(unchanged inputs: existing outputs kept)")
    return 0
