"""Tool-tip projection benchmark: every method on every split of the ds28 recording.

Run ``python benchmarks/tooltips.py [--quick] [--json OUT]``.  Prints, per split
and method, the median / mean / 95th-percentile pixel error in the left and
right images, the single-sample latency and the training time (wall and CPU), with the seed
paper's figures (network 7 px, calibration + kinematics 50 px) beside them and
each method's median as a ratio of the paper's network re-implemented here
(``mlp``), measured in the same run.

``--knn K`` adds a nearest-neighbour row (K neighbours in the standardised 6-D
input space, per tool): what memorising the training frames reaches on the split.
``--curve-every N`` records the networks' learning curves (test median px every N
epochs against CPU seconds).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


import numpy as np
from sklearn.neighbors import KNeighborsRegressor

from ralpmr.tooltips.data import TOOLS, load_recording
from ralpmr.tooltips.evaluate import PAPER_MEDIAN_PX, error_summary, evaluate
from ralpmr.tooltips.models import METHODS, HybridModel, aligned_samples, make_model
from ralpmr.tooltips.splits import SPLITS, split_frames

DATA = Path(os.environ.get("RALPMR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")) / "davinci-ar-ds28"


def knn_result(rec, train, test, split: str, k: int, latency_frames: float = 0.0) -> dict:
    """Errors of K-nearest-neighbour regression on the standardised inputs, per tool."""
    t0 = time.perf_counter()
    s, t = aligned_samples(rec, train, latency_frames), aligned_samples(rec, test, latency_frames)
    pred = np.full_like(t.pixels, np.nan)
    for tool in range(len(TOOLS)):
        ms, mt = s.tool == tool, t.tool == tool
        X, Xt = np.c_[s.tool_xyz[ms], s.camera_xyz[ms]], np.c_[t.tool_xyz[mt], t.camera_xyz[mt]]
        mu, sd = X.mean(0), X.std(0)
        knn = KNeighborsRegressor(n_neighbors=k).fit((X - mu) / sd, s.pixels[ms].reshape(-1, 4))
        pred[mt] = knn.predict((Xt - mu) / sd).reshape(-1, 2, 2)
    err = np.linalg.norm(pred - t.pixels, axis=-1)
    name = f"knn{k}" + ("-sync" if latency_frames else "")
    return {"method": name, "split": split, "n_test": len(t), "left": error_summary(err[:, 0]),
            "right": error_summary(err[:, 1]), "latency_ms": float("nan"), "train_s": time.perf_counter() - t0}


def _curve_recorder(rec, test, latency_frames, every):
    """An ``on_epoch`` callback recording (tool, epoch, CPU s, test median px) every *every* epochs."""
    t = aligned_samples(rec, test, latency_frames)
    curve, c0 = [], time.process_time()

    def on_epoch(tool, epoch, predict):
        if epoch % every and epoch != 1:
            return
        m = t.tool == tool
        err = np.linalg.norm(predict(t.tool_xyz[m], t.camera_xyz[m]) - t.pixels[m], axis=-1)
        curve.append({"tool": TOOLS[tool], "epoch": epoch, "cpu_s": round(time.process_time() - c0, 1),
                      "test_median_px": round(float(np.median(err)), 2)})
        print(f"    curve {TOOLS[tool]} epoch {epoch:4d}  cpu {curve[-1]['cpu_s']:6.1f} s  "
              f"test median {curve[-1]['test_median_px']:6.2f} px", flush=True)

    return curve, on_epoch


def _fit(method, rec, train, test, split, fitted, small, mlp_options, curve_every):
    """Fit *method* (reusing a fitted ``pinhole-sync``); returns (model, fit wall s, fit CPU s, curve)."""
    t0, c0 = time.perf_counter(), time.process_time()
    if method == "hybrid" and "pinhole-sync" in fitted:
        model = HybridModel(base=fitted["pinhole-sync"]).fit(rec, train)
        base = fitted["pinhole-sync"].info
        return model, time.perf_counter() - t0 + base["fit_s"], time.process_time() - c0, None
    if not method.startswith("mlp"):
        model = make_model(method, small=small).fit(rec, train)
        return model, time.perf_counter() - t0, time.process_time() - c0, None
    opts = {"validation": "none" if split == "random" else "blocked", **mlp_options}  # as fit_model does
    if method == "mlp-sync":
        opts["latency_frames"] = fitted["pinhole-sync"].latency_frames if "pinhole-sync" in fitted else \
            make_model("pinhole-sync", small=small).fit(rec, train).latency_frames
    model = make_model(method, small=small, **opts)
    t0, c0 = time.perf_counter(), time.process_time()  # the network's own training time
    curve, on_epoch = _curve_recorder(rec, test, model.latency_frames, curve_every) if curve_every else (None, None)
    model.fit(rec, train, on_epoch=on_epoch)
    return model, time.perf_counter() - t0, time.process_time() - c0, curve


def run(methods, splits, small: bool, mlp_options: dict, knn: int = 0, curve_every: int = 0):
    rec = load_recording(DATA)
    results = []
    for split in splits:
        train, test = split_frames(rec.n_frames, split)
        fitted = {}
        for method in methods:
            model, fit_s, fit_cpu_s, curve = _fit(method, rec, train, test, split, fitted, small, mlp_options,
                                                  curve_every)
            fitted[method] = model
            r = evaluate(model, rec, split, test_frames=test)
            r.update(train_s=fit_s, train_cpu_s=fit_cpu_s)
            if method.startswith("mlp"):
                r.update(epochs_run=model.info.get("epochs_run"), best_epoch=model.info.get("best_epoch"),
                         learning_curve=curve)
            results.append(r)
            print(_row(r), flush=True)
        if knn:
            lats = [0.0] + ([fitted["pinhole-sync"].latency_frames] if "pinhole-sync" in fitted else [])
            for lat in lats:
                results.append(knn_result(rec, train, test, split, knn, lat))
                print(_row(results[-1]), flush=True)
    return results


def _row(r):
    return (f"{r['split']:<8} {r['method']:<13} left {r['left']['median_px']:6.1f} / {r['left']['mean_px']:6.1f} / "
            f"{r['left']['p95_px']:6.1f}   right {r['right']['median_px']:6.1f} / {r['right']['mean_px']:6.1f} / "
            f"{r['right']['p95_px']:6.1f}   {r['latency_ms']:.3f} ms   train {r['train_s']:.0f} s"
            + (f" ({r['train_cpu_s']:.0f} s CPU)" if "train_cpu_s" in r else "")
            + (f"   epochs {r.get('epochs_run')} (best {r.get('best_epoch')})" if r.get("epochs_run") else ""))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--splits", nargs="+", default=list(SPLITS), choices=SPLITS)
    ap.add_argument("--quick", action="store_true", help="small networks / few iterations")
    ap.add_argument("--mlp-cpu-budget", type=float, default=None,
                    help="CPU seconds for both tool networks together (default: the model's, 290 s)")
    ap.add_argument("--mlp-epochs", type=int, default=None, help="epochs per tool network (default: the model's)")
    ap.add_argument("--mlp-batch-size", type=int, default=None, help="network mini-batch (default: the model's, 128)")
    ap.add_argument("--mlp-validation", choices=("none", "random", "blocked"), default=None,
                    help="network validation frames (default: none on the random split, else blocked)")
    ap.add_argument("--knn", type=int, default=0, metavar="K", help="add a K-nearest-neighbour row per split")
    ap.add_argument("--curve-every", type=int, default=0, metavar="N",
                    help="record the networks' test error every N epochs (learning curve)")
    ap.add_argument("--json", help="write all results here")
    a = ap.parse_args(argv)
    if not DATA.exists():
        sys.exit(f"benchmark data not found: {DATA}")
    print(f"data: {DATA}\npaper: network {PAPER_MEDIAN_PX['network']:.0f} px median, "
          f"calibration + kinematics {PAPER_MEDIAN_PX['calibration+kinematics']:.0f} px median\n"
          "split    method        left median / mean / p95 px   right median / mean / p95 px   latency   training")
    mlp_options = {}
    if a.mlp_cpu_budget is not None:
        mlp_options["cpu_budget_s"] = a.mlp_cpu_budget
    if a.mlp_epochs is not None:
        mlp_options["epochs"] = a.mlp_epochs
    if a.mlp_batch_size is not None:
        mlp_options["batch_size"] = a.mlp_batch_size
    if a.mlp_validation is not None:
        mlp_options["validation"] = a.mlp_validation
    results = run(a.methods, a.splits, a.quick, mlp_options, knn=a.knn, curve_every=a.curve_every)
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
