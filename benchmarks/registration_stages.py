"""Registration stage timings on the demo capture, with its truth errors.

    python benchmarks/registration_stages.py [--case cases/demo] [--repeat 3]

Reconstructs the case's intra-op pair once, then runs the capture's registration
(:func:`ralpmr.pipeline.capture.register_capture` on the scene masks, segmented once before, as the
capture does beside the reconstruction: what its ``register`` stage times)
``--repeat`` times on it and prints, per stage of ``registration.json``'s ``timings_s``
(prepare, prior, fuzzy_levels, polish, confidence, report), the minimum and the median of the
wall seconds and the median of the process's CPU seconds (``diagnostics.cpu_s``: on a loaded
machine the wall seconds drift with the other jobs, the CPU seconds much less), the whole
``register_capture`` call (with the visible-tissue selection and the prostate's image share), and
the pose's errors against ``truth/truth.json``.  The pre-op's registration memo is warmed
first, as the capture does beside the reconstruction (``warm_registration``, timed on its own
line), and one more call on a copy of the pre-op with an empty memo shows what the warm-up
saves.  To compare two checkouts, run it from each in turn
(alternating, on the same machine minutes): this machine's absolute times drift with its load.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from ralpmr.case import open_case  # noqa: E402
from ralpmr.io.calibration import load_calibration  # noqa: E402
from ralpmr.pipeline.capture import register_capture, warm_registration  # noqa: E402
from ralpmr.pipeline.report import truth_errors_for  # noqa: E402
from ralpmr.preop_cache import load_preop_fast  # noqa: E402
from ralpmr.io.images import load_stereo_pair  # noqa: E402
from ralpmr.stereo.reconstruct import reconstruct_stereo  # noqa: E402
from ralpmr.stereo.segment import segment_scene  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default=str(REPO / "cases" / "demo"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    case = open_case(args.case, need=("preop",))
    calib = load_calibration(case.require_calibration())
    left, right = load_stereo_pair(case.root / "intraop" / "left.png", case.root / "intraop" / "right.png", calib)
    preop = load_preop_fast(case.preop_dir, write_bundle=False)
    rec = reconstruct_stereo(left, right, calib, None)
    masks = segment_scene(left)
    t0, c0 = time.perf_counter(), time.process_time()
    register_capture(dataclasses.replace(preop), rec, left, calib, masks=masks)  # a fresh pre-op: its memo is empty
    cold = (time.perf_counter() - t0, time.process_time() - c0)
    t0, c0 = time.perf_counter(), time.process_time()
    warm_registration(preop)
    warm = (time.perf_counter() - t0, time.process_time() - c0)
    rows, cpu_rows, calls, result = [], [], [], None
    for _ in range(max(1, args.repeat)):
        t0, c0 = time.perf_counter(), time.process_time()
        result, *_ = register_capture(preop, rec, left, calib, masks=masks)
        calls.append((time.perf_counter() - t0, time.process_time() - c0))
        rows.append(result.extras["timings_s"])
        cpu_rows.append(result.extras["cpu_s"])
    assert result is not None
    print(f"{'stage':14s} {'min s':>8s} {'median s':>9s} {'median cpu s':>13s}")
    for stage in rows[0]:
        values = [r[stage] for r in rows]
        cpu = statistics.median(r[stage] for r in cpu_rows)
        print(f"{stage:14s} {min(values):8.3f} {statistics.median(values):9.3f} {cpu:13.3f}")
    totals = [sum(r.values()) for r in rows]
    cpu_total = statistics.median(sum(r.values()) for r in cpu_rows)
    print(f"{'total':14s} {min(totals):8.3f} {statistics.median(totals):9.3f} {cpu_total:13.3f}")
    wall = [w for w, _ in calls]
    cpu_call = statistics.median(c for _, c in calls)
    print(f"{'register_capture':14s} {min(wall):8.3f} {statistics.median(wall):9.3f} {cpu_call:13.3f}")
    print(f"{'  memo cold':14s} {cold[0]:8.3f} {'':9s} {cold[1]:13.3f}   (one call, the memo empty)")
    print(f"{'warm-up':14s} {warm[0]:8.3f} {'':9s} {warm[1]:13.3f}   (warm_registration, beside the reconstruction)")
    truth = truth_errors_for(case.root, result.T_mri_to_camera) or {}
    print(f"status {result.status} {result.reason}".rstrip())
    print(
        f"rotation error {truth.get('rotation_error_deg', float('nan')):.6f} deg, tumour TRE "
        f"{truth.get('tumour_tre_mm', float('nan')):.6f} mm, predicted TRE {result.predicted_tre_mm:.6f} mm"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
