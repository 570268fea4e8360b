"""Capture write and nudge seconds on the phantom, with the baseline measured in the same run.

    python benchmarks/nudge.py [--repeat 3] [--phantom DIR]

Workload: a pre-op'd phantom case (seed 3, the overlay's structures); one automatic capture,
then ``--repeat`` nudges and one undo.  Printed: the capture's ``write`` stage (what the
capture record adds: ``surface.npz``, the calibration copy, the revision links), the seconds
of one nudge and of one undo (median), and the bytes one revision adds.

Baseline, same run, same data: rendering the same nudge (scene + overlay for the new
transform, the part every nudge must pay) without writing anything — so the ratio says what
writing one complete revision atomically costs on top.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--phantom", help="an existing phantom folder (with case/); default: make seed 3")
    args = ap.parse_args()

    import numpy as np

    import ralpmr.pipeline.capture as capture
    import ralpmr.pipeline.nudge as nudge
    from ralpmr.pipeline.capture import run_capture
    from ralpmr.pipeline.nudge import nudge_capture
    from ralpmr.pipeline.records import load_preop
    from ralpmr.pipeline.render import overlay_image, scene_glb
    from ralpmr.case import open_case
    from ralpmr.io.calibration import load_calibration
    from ralpmr.phantom import make_phantom
    from ralpmr.pipeline.preop import run_preop
    from ralpmr.io.images import read_image_rgb

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        src = Path(args.phantom) if args.phantom else tmp / "phantom"
        if not args.phantom:
            make_phantom(src, seed=3, force=True)
        case = tmp / "case"
        shutil.copytree(src / "case", case, ignore=shutil.ignore_patterns("calib"))
        run_preop(case, organs=["prostate", "tumor_1", "urethra", "nvb_left", "nvb_right"], write_scene=False)
        res = run_capture(case, case / "intraop" / "left.png", case / "intraop" / "right.png", capture_id="b")
        folder = res.folder
        print(f"ralpmr from {capture.__file__}")
        print(f"capture write stage: {res.timings_s['write']:.3f} s (total {res.timings_s['total']:.2f} s)")

        preop = load_preop(open_case(case).preop_dir)
        calib = load_calibration(case / "calibration.json")
        left = read_image_rgb(folder / "left.png")
        T = res.registration.T
        nudge_s, render_s = [], []
        size0 = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file() and not p.is_symlink())
        for k in range(args.repeat):
            t = time.perf_counter()
            scene_glb(preop, T, calib, None, {})
            overlay_image(left, preop, T, calib, "ok", "")
            render_s.append(time.perf_counter() - t)
            t = time.perf_counter()
            nudge_capture(case, "b", translate_mm=(0.5, 0, 0))
            nudge_s.append(time.perf_counter() - t)
        size1 = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file() and not p.is_symlink())
        revert_s = float("nan")
        if hasattr(nudge, "revert_capture"):
            t = time.perf_counter()
            nudge.revert_capture(case, "b", 0)
            revert_s = time.perf_counter() - t
        n, r = statistics.median(nudge_s), statistics.median(render_s)
        print(f"nudge (load, render, score, write one revision, swap): median {n:.3f} s of {args.repeat}")
        print(f"baseline render only (scene + overlay, no surface, nothing written): median {r:.3f} s; ratio {n / r:.2f}")
        print(f"undo: {revert_s:.3f} s")
        print(f"one revision adds {(size1 - size0) / args.repeat / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
