"""``ralpmr tooltips``: train and evaluate markerless tool-tip projection models."""

from __future__ import annotations

import argparse
import sys

HELP = "train / evaluate tool-tip projection (robot kinematics → tip pixels in both endoscope images)"

METHOD_CHOICES = ("mlp", "pinhole", "pinhole-sync", "hybrid", "mlp-sync")
SPLIT_CHOICES = ("random", "blocked", "tail")
TRAIN_EXAMPLE = (
    "example: ralpmr tooltips train --data ../shared/data/davinci-ar-ds28 --method hybrid -o tips.npz "
    "&& ralpmr tooltips evaluate --model tips.npz --data ../shared/data/davinci-ar-ds28"
)


def add_parser(sub, parent) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "tooltips",
        parents=[parent],
        help=HELP,
        description=(
            "Markerless tool-tip AR on a da Vinci recording (a folder like davinci-ar-ds28 with "
            "dataset28.csv and tool_img_pos_{left,right}.csv; see docs/tooltips.md). `train` fits a "
            "model on a split's training frames and writes it (.npz, no pickle); `evaluate` scores a "
            "model on the split's test frames. Splits are deterministic, so every method is scored on "
            "the same frames."
        ),
        epilog=TRAIN_EXAMPLE,
    )
    tsub = p.add_subparsers(dest="tooltips_command", metavar="<action>", required=True)
    t = tsub.add_parser(
        "train",
        parents=[parent],
        help="fit a projection model",
        description=(
            "Fit a projection model on the training frames of --split. Methods: mlp (the paper's "
            "6→4×1024→4 network), pinhole (calibration + kinematics with an RCM-pivoting endoscope), "
            "pinhole-sync (pinhole + fitted video latency), hybrid (pinhole-sync + kernel ridge on its "
            "residual; the most accurate on unseen poses), mlp-sync (the network on latency-aligned "
            "kinematics; the most accurate on the random split)."
        ),
        epilog=TRAIN_EXAMPLE,
    )
    t.add_argument("--data", required=True, metavar="DIR", help="recording folder")
    t.add_argument("--method", choices=METHOD_CHOICES, default="hybrid", help="model (default: %(default)s)")
    t.add_argument(
        "--split", choices=SPLIT_CHOICES, default="blocked", help="frames to train on (default: %(default)s)"
    )
    t.add_argument("--all-frames", action="store_true", help="train on every frame (for deployment; no test set)")
    t.add_argument("--small", action="store_true", help="a quick, small configuration (tests and demos)")
    t.add_argument("-o", "--output", required=True, metavar="MODEL.npz", help="model file to write")
    t.set_defaults(func=run_train, prog=t.prog)  # errors name the action, as argparse's do

    e = tsub.add_parser(
        "evaluate",
        parents=[parent],
        help="score a model on a split's test frames",
        description="Print median/mean/95th-percentile pixel errors per camera and the single-sample latency.",
        epilog=(
            "example: ralpmr tooltips evaluate --model tips.npz --data ../shared/data/davinci-ar-ds28 --json eval.json"
        ),
    )
    e.add_argument("--model", required=True, metavar="MODEL.npz", help="model file from `ralpmr tooltips train`")
    e.add_argument("--data", required=True, metavar="DIR", help="recording folder")
    e.add_argument(
        "--split",
        choices=SPLIT_CHOICES,
        default=None,
        help="test frames (default: the split the model was trained on, else blocked)",
    )
    e.add_argument(
        "-o", "--json", metavar="OUT.json", help="also write the result as JSON (-o as every command's output)"
    )
    e.set_defaults(func=run_evaluate, prog=e.prog)
    return p


def run_train(args) -> int:
    from ..log import get_logger
    from ..tooltips.data import load_recording
    from ..tooltips.models import fit_model
    from ..tooltips.projector import save_model
    from ..tooltips.splits import split_frames
    from . import check_output_file

    check_output_file(args.output)  # before minutes of training
    log = get_logger("tooltips")
    rec = load_recording(args.data)
    if args.all_frames:
        import numpy as np

        train, split = np.arange(rec.n_frames), "all"
    else:
        train, _ = split_frames(rec.n_frames, args.split)
        split = args.split
    model = fit_model(args.method, rec, train, small=args.small, split=None if args.all_frames else split)
    save_model(args.output, model, extra={"split": split, "data": str(rec.source), "n_train_frames": int(len(train))})
    log.info("%s model trained on %d frames (%s split) → %s", args.method, len(train), split, args.output)
    return 0


def run_evaluate(args) -> int:
    from ..io.atomic import atomic_write_json
    from ..tooltips.data import load_recording
    from ..tooltips.evaluate import evaluate, format_table
    from ..tooltips.projector import load_model
    from ..tooltips.splits import frames_seen_in_training
    from . import check_output_file

    check_output_file(args.json)
    model, header = load_model(args.model)
    split = str(args.split or (header.get("split") if header.get("split") in SPLIT_CHOICES else "blocked"))
    rec = load_recording(args.data)
    result = evaluate(model, rec, split)
    trained_on = header.get("split")
    if trained_on not in (None, split):
        result["trained_on_split"] = trained_on
        seen, n_test = frames_seen_in_training(rec.n_frames, str(trained_on), split)
        result["test_frames_seen_in_training"] = seen
        if seen:
            print(
                f"ralpmr tooltips evaluate: warning: {args.model}: trained on the {trained_on} split, so {seen} of the "
                f"{n_test} {split} test frames were among its training frames and these errors flatter it; "
                f"evaluate it on --split {trained_on}, or train it on --split {split}",
                file=sys.stderr,
            )
    print(format_table([result]))
    if args.json:
        atomic_write_json(args.json, result)
    return 0
