"""``ralpmr phantom``: generate a digital phantom case with exact ground truth."""

from __future__ import annotations

import argparse

from . import number_type

HELP = "generate a digital phantom case (MRI DICOM + RTSTRUCT, stereo views, calibration) with exact ground truth"


def add_parser(sub, parent) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "phantom",
        parents=[parent],
        help=HELP,
        description=(
            "Write OUT_DIR/case/ — a complete case: mri/ (axial T2-like MR DICOM series, 0.5 mm pixels, "
            "3 mm slices, plus rtstruct.dcm with Prostate, Bladder, Rectum, SeminalVesicles, Urethra, NVB_L, "
            "NVB_R, Lesion1), calibration.json (the true stereo calibration), calib/left_NN.png + right_NN.png "
            "(checkerboard pairs) and intraop/left.png + right.png (a stereo capture from the RALP view) — and "
            "OUT_DIR/truth/ beside it: truth.json (T_mri_to_camera, calibration, tumour and prostate centres, "
            "board), depth_left.npy (true left-camera depth per pixel, mm, NaN = nothing hit) and "
            "surfaces/<organ>.npy (dense points on each true surface, patient LPS mm), labels_left.png (0 other, "
            "1 organ, 2 instrument, 3 fat). The truth is exact by "
            "construction: the images are rendered from the same analytic meshes. Same seed, same phantom. "
            "See docs/phantom.md."
        ),
        epilog="example: ralpmr phantom /tmp/p --seed 3 && ralpmr preop /tmp/p/case",
    )
    p.add_argument("out_dir", metavar="OUT_DIR", help="output folder (created; its parent must exist)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        metavar="N",
        help="random seed: anatomy, camera, pose, textures, noise (default: %(default)s)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing non-empty OUT_DIR/case and OUT_DIR/truth")
    p.add_argument(
        "--scene",
        choices=("clean", "surgical"),
        default="clean",
        help="clean: the gland in its tissue bed (default); surgical: plus two instruments, a fat pad over "
        "the apex side, a compressed gland with a retraction bump and haze, with truth/labels_left.png "
        "(0 other, 1 organ, 2 instrument, 3 fat) and the displaced tumour in truth.json",
    )
    p.add_argument(
        "--image-scale",
        type=number_type(float, at_least=0.2, at_most=1),
        default=1.0,
        metavar="F",
        help="endoscope image resolution relative to 1280x1024, 0.2-1 (default: %(default)s; 0.5 for fast tests)",
    )
    p.add_argument(
        "--pairs",
        type=number_type(int, at_least=0, at_most=99),
        default=12,
        metavar="K",
        help="number of checkerboard stereo pairs (default: %(default)s)",
    )
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..phantom import make_phantom

    doc = make_phantom(
        args.out_dir,
        seed=args.seed,
        force=args.force,
        calibration_pairs=args.pairs,
        scene=args.scene,
        image_scale=args.image_scale,
    )
    if args.verbose:
        print(f"phantom (seed {args.seed}): case in {doc['case_dir']}, truth in {doc['truth_dir']}")
    return 0
