"""Capture → scene.glb on disk: seconds per stage, beside a bare OpenCV SGBM on the same pair.

    python benchmarks/end_to_end.py [--case cases/demo] [--repeat 3]

Generates the demo phantom case if it is missing, fits pre-op once, then times
``ralpmr.capture.run_capture`` (in-process, so Python start-up is not counted) and, in the same
run, the plain OpenCV baseline: rectify + full-resolution SGBM over 320 disparities + reproject.
Target (issue 6): scene and overlay on disk ≤ 1.5 s; the paper: under a minute.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from ralpmr.capture import run_capture  # noqa: E402
from ralpmr.cli.demo import ensure_demo_case  # noqa: E402
from ralpmr.io.calibration import load_calibration, stereo_rectify  # noqa: E402
from ralpmr.shape.preop import run_preop  # noqa: E402


def opencv_baseline(left_path: Path, right_path: Path, calib) -> float:
    """Rectify + full-resolution SGBM over 320 disparities (−160..160) + reproject; seconds."""
    t0 = time.perf_counter()
    left = cv2.imread(str(left_path), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(right_path), cv2.IMREAD_GRAYSCALE)
    R1, R2, P1, P2, Q, *_ = stereo_rectify(calib)
    size = calib.image_size
    m1 = cv2.initUndistortRectifyMap(calib.left.K, calib.left.dist, R1, P1, size, cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(calib.right.K, calib.right.dist, R2, P2, size, cv2.CV_32FC1)
    lr = cv2.remap(left, *m1, cv2.INTER_LINEAR)
    rr = cv2.remap(right, *m2, cv2.INTER_LINEAR)
    sgbm = cv2.StereoSGBM_create(minDisparity=-160, numDisparities=320, blockSize=5, P1=8 * 25, P2=32 * 25,
                                 uniquenessRatio=5, mode=cv2.STEREO_SGBM_MODE_SGBM)
    disp = sgbm.compute(lr, rr).astype(np.float32) / 16.0
    pts = cv2.reprojectImageTo3D(disp, Q)
    _ = pts[disp > -160]
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", type=Path, default=None, help="a phantom case (default: a fresh one in a temp folder)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        case = args.case or Path(tmp) / "demo"
        ensure_demo_case(case)
        run_preop(case)
        calib = load_calibration(case / "calibration.json")
        left, right = case / "intraop" / "left.png", case / "intraop" / "right.png"
        opencv_baseline(left, right, calib)  # warm-up (OpenCV's thread pool, page cache)
        stages, totals, base = [], [], []
        status = None
        for i in range(args.repeat):
            base.append(opencv_baseline(left, right, calib))
            t0 = time.perf_counter()
            res = run_capture(case, left, right, capture_id=f"bench-{time.time_ns()}")
            totals.append(time.perf_counter() - t0)
            stages.append(res.registration["timings_s"])
            status = res.registration.get("status")
            if i < args.repeat - 1:
                shutil.rmtree(res.folder)  # keep the last run's outputs only
        print(f"end-to-end capture on {case.name} ({calib.image_size[0]}x{calib.image_size[1]}), {args.repeat} runs, "
              f"registration {status}")
        print(f"{'stage':<14}{'median s':>10}")
        for k in stages[0]:
            print(f"{k:<14}{statistics.median(s[k] for s in stages):>10.3f}")
        t, b = statistics.median(totals), statistics.median(base)
        print(f"{'capture total':<14}{t:>10.3f}   (scene.glb + overlay.png on disk; target ≤ 1.5 s, paper: < 60 s)")
        print(f"{'opencv SGBM':<14}{b:>10.3f}   (rectify + full-res SGBM over 320 disparities + reproject, same run)")
        print(f"ratio capture / bare OpenCV SGBM: {t / b:.2f}")
        if args.case:
            print(f"last run's outputs: {res.folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
