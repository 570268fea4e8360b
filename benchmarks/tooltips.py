"""Tool-tip projection benchmark: every method on every split of the ds28 recording.

Run ``python benchmarks/tooltips.py [--quick] [--json OUT]``.  Prints, per split
and method, the median / mean / 95th-percentile pixel error in the left and
right images, the single-sample latency and the training time, with the seed
paper's figures (network 7 px, calibration + kinematics 50 px) beside them and
each method's median as a ratio of the paper's network re-implemented here
(``mlp``), measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


from ralpmr.tooltips.data import load_recording
from ralpmr.tooltips.evaluate import PAPER_MEDIAN_PX, evaluate
from ralpmr.tooltips.models import METHODS, HybridModel, make_model
from ralpmr.tooltips.splits import SPLITS, split_frames

DATA = Path(os.environ.get("RALPMR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")) / "davinci-ar-ds28"


def run(methods, splits, small: bool, mlp_time_limit_s: float):
    rec = load_recording(DATA)
    results = []
    for split in splits:
        train, test = split_frames(rec.n_frames, split)
        fitted = {}
        val = "random" if split == "random" else "blocked"  # networks validate like they are tested
        for method in methods:
            t0 = time.perf_counter()
            if method == "hybrid" and "pinhole-sync" in fitted:
                model = HybridModel(base=fitted["pinhole-sync"]).fit(rec, train)
                fit_s = time.perf_counter() - t0 + fitted["pinhole-sync"].info["fit_s"]
            elif method == "mlp-sync":
                lat = fitted["pinhole-sync"].latency_frames if "pinhole-sync" in fitted else \
                    make_model("pinhole-sync", small=small).fit(rec, train).latency_frames
                model = make_model("mlp-sync", small=small, latency_frames=lat, validation=val,
                                   **({} if small else {"time_limit_s": mlp_time_limit_s})).fit(rec, train)
                model.method = "mlp-sync"
                fit_s = time.perf_counter() - t0
            else:
                opts = {"time_limit_s": mlp_time_limit_s} if method == "mlp" and not small else {}
                if method == "mlp":
                    opts["validation"] = val
                model = make_model(method, small=small, **opts).fit(rec, train)
                fit_s = time.perf_counter() - t0
            fitted[method] = model
            r = evaluate(model, rec, split, test_frames=test)
            r["train_s"] = fit_s
            if method.startswith("mlp"):
                r["epochs_run"] = model.info.get("epochs_run")
                r["best_epoch"] = model.info.get("best_epoch")
            results.append(r)
            print(_row(r), flush=True)
    return results


def _row(r):
    return (f"{r['split']:<8} {r['method']:<13} left {r['left']['median_px']:6.1f} / {r['left']['mean_px']:6.1f} / "
            f"{r['left']['p95_px']:6.1f}   right {r['right']['median_px']:6.1f} / {r['right']['mean_px']:6.1f} / "
            f"{r['right']['p95_px']:6.1f}   {r['latency_ms']:.3f} ms   train {r['train_s']:.0f} s"
            + (f"   epochs {r.get('epochs_run')} (best {r.get('best_epoch')})" if r.get("epochs_run") else ""))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--splits", nargs="+", default=list(SPLITS), choices=SPLITS)
    ap.add_argument("--quick", action="store_true", help="small networks / few iterations")
    ap.add_argument("--mlp-time-limit", type=float, default=150.0, help="seconds per tool network (default 150)")
    ap.add_argument("--json", help="write all results here")
    a = ap.parse_args(argv)
    if not DATA.exists():
        sys.exit(f"benchmark data not found: {DATA}")
    print(f"data: {DATA}\npaper: network {PAPER_MEDIAN_PX['network']:.0f} px median, "
          f"calibration + kinematics {PAPER_MEDIAN_PX['calibration+kinematics']:.0f} px median\n"
          "split    method        left median / mean / p95 px   right median / mean / p95 px   latency   training")
    results = run(a.methods, a.splits, a.quick, a.mlp_time_limit)
    print("\nsummary (median px, mean of left and right; ratio to this run's mlp, and to the paper's 7 px / 50 px):")
    for split in a.splits:
        rs = {r["method"]: r for r in results if r["split"] == split}
        base = rs.get("mlp")
        for m, r in rs.items():
            med = (r["left"]["median_px"] + r["right"]["median_px"]) / 2
            ratio = "" if base is None else f"  x{med / ((base['left']['median_px'] + base['right']['median_px']) / 2):.2f} of mlp"
            print(f"  {split:<8} {m:<13} {med:6.1f} px{ratio}   x{med / PAPER_MEDIAN_PX['network']:.2f} of paper network, "
                  f"x{med / PAPER_MEDIAN_PX['calibration+kinematics']:.2f} of paper calibration")
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
