"""Shape-fit benchmark: hybrid ESQ+RBF (and Poisson) models on phantom cases and real labels.

Per organ: method, parameter count, fit error (contour points → model surface: mean / p95 /
max, mm), seconds, and the ESQ-only ablation beside the hybrid model (the baseline measured
in the same run).  Phantom organs also get the mean symmetric distance to the true surface.
The RALP mixed-reality paper's figures (294 parameters, 0.36 mm, 7.5 s) are printed beside.

    python benchmarks/shape_fit.py [--seeds 3 11] [--no-phantom]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
# as the tests and the other benchmarks: a worktree's ../shared/data is not the data's folder
SHARED = Path(os.environ.get("RALPMR_SHARED_DATA", REPO.parent / "shared" / "data"))
PAPER = {"n_params": 294, "mean_mm": 0.36, "seconds": 7.5}


def fit_row(name, contours, method, truth=None, slice_normal=None):
    from ralpmr.shape.hybrid import fit_hybrid
    from ralpmr.shape.metrics import error_summary, point_to_mesh_distance, symmetric_surface_distance
    from ralpmr.shape.preop import model_organ

    pts = np.vstack(contours)
    m = model_organ(name, contours, method=method, slice_normal=slice_normal, fallback_mm=None)
    row = {"name": name, "method": m.method, "n_params": m.n_params, "fit": m.fit_error_mm, "seconds": m.seconds,
           "n_points": len(pts), "n_slices": m.n_slices}
    if truth is not None:
        row["truth_mm"] = symmetric_surface_distance(m.vertices, m.faces, truth)["mean"]
    if m.method == "hybrid":
        t0 = time.perf_counter()
        esq = fit_hybrid(contours, rbf_frequencies=())
        V, F = esq.reconstruct(32)
        row["esq"] = {"n_params": esq.n_params, "fit": error_summary(point_to_mesh_distance(pts, V, F)),
                      "seconds": time.perf_counter() - t0}
        if truth is not None:
            row["esq"]["truth_mm"] = symmetric_surface_distance(V, F, truth)["mean"]
    return row


def print_rows(title, rows):
    print(f"\n## {title}")
    print(f"{'structure':34s} {'method':8s} {'params':>6s} {'mean':>6s} {'p95':>6s} {'max':>6s} {'s':>6s} {'truth':>6s} | "
          f"{'ESQ-only: params':>16s} {'mean':>6s} {'s':>6s} {'truth':>6s} | hybrid/ESQ error")
    for r in rows:
        f = r["fit"]
        truth = f"{r['truth_mm']:6.3f}" if "truth_mm" in r else "     -"
        n = "-" if r["n_params"] is None else str(r["n_params"])
        line = f"{r['name']:34s} {r['method']:8s} {n:>6s} {f['mean']:6.3f} {f['p95']:6.3f} {f['max']:6.3f} {r['seconds']:6.2f} {truth} | "
        if "esq" in r:
            e = r["esq"]
            et = f"{e['truth_mm']:6.3f}" if "truth_mm" in e else "     -"
            line += f"{e['n_params']:>16d} {e['fit']['mean']:6.3f} {e['seconds']:6.2f} {et} | {f['mean'] / e['fit']['mean']:.2f}"
        else:
            line += f"{'(Poisson: no ESQ ablation)':>38s} |"
        print(line)


def phantom_rows(seed: int):
    from ralpmr.case import open_case
    from ralpmr.organs import organ_method
    from ralpmr.phantom import make_phantom
    from ralpmr.pipeline.structures import read_structures

    with tempfile.TemporaryDirectory() as tmp:
        make_phantom(tmp, seed=seed, calibration_pairs=0)
        s = read_structures(open_case(Path(tmp) / "case"))
        rows = []
        for organ, rois in s.organ_rois.items():
            contours = [c for r in rois for c in s.contours[r]]
            truth = np.load(Path(tmp) / "truth" / "surfaces" / f"{organ}.npy")
            rows.append(fit_row(f"phantom {seed}/{organ}", contours, organ_method(organ), truth, s.slice_normal))
            if organ in ("rectum", "seminal_vesicles"):  # the hybrid model beside the Poisson fallback
                rows.append(fit_row(f"phantom {seed}/{organ} (Poisson)", contours, "poisson", truth, s.slice_normal))
        return rows


def real_rows():
    rows = []
    msd = SHARED / "msd-prostate-00-zonal-label" / "mask_00.nii"
    if msd.is_file():
        from ralpmr.io.nifti import label_contours, read_label_volume

        vol = read_label_volume(msd)
        for name, vals in (("gland (PZ+TZ)", [1, 2]), ("transition zone", [2]), ("peripheral zone", [1])):
            rows.append(fit_row(f"MSD prostate_00 {name}", label_contours(vol, vals), "hybrid"))
    rs = SHARED / "dicom-rtstruct-samples" / "dicompyler-core-breast" / "rtss.dcm"
    if rs.is_file():
        from ralpmr.io.rtstruct import read_rtstruct

        s = read_rtstruct(rs)
        for roi in ("Heart", "Tumor Bed", "Breast"):
            rows.append(fit_row(f"dicompyler breast RTSS {roi}", s.roi(roi).contours, "hybrid"))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="*", default=[3, 11])
    ap.add_argument("--no-phantom", action="store_true")
    args = ap.parse_args(argv)
    import open3d  # noqa: F401  (import outside the timings)

    print(f"paper (RALP MR system, prostate): {PAPER['n_params']} parameters, mean error {PAPER['mean_mm']} mm, "
          f"{PAPER['seconds']} s per fit")
    print("columns: fit error = contour points → model surface (mm); truth = mean symmetric distance to the true "
          "surface (mm); s = seconds (fit + meshing + error)")
    all_rows = []
    real = real_rows()
    if not real:  # the section printed empty, as if there were no real data to fit
        print(f"\n## real labels: none found under {SHARED} (set RALPMR_SHARED_DATA)")
    print_rows("real labels", real)
    all_rows += real
    if not args.no_phantom:
        for seed in args.seeds:
            rows = phantom_rows(seed)
            print_rows(f"phantom seed {seed}", rows)
            all_rows += rows
    prostates = [r for r in all_rows if r["name"].endswith("/prostate") or "gland" in r["name"]]
    if prostates:
        mean = np.mean([r["fit"]["mean"] for r in prostates])
        secs = np.mean([r["seconds"] for r in prostates])
        params = int(np.mean([r["n_params"] for r in prostates]))
        esq = np.mean([r["esq"]["fit"]["mean"] for r in prostates])
        print(f"\nprostate ({len(prostates)} fits): {params} params, mean error {mean:.3f} mm, {secs:.2f} s | "
              f"ESQ-only {esq:.3f} mm (hybrid/ESQ {mean / esq:.2f}) | "
              f"paper {PAPER['n_params']} params, {PAPER['mean_mm']} mm, {PAPER['seconds']} s "
              f"(error ratio ours/paper {mean / PAPER['mean_mm']:.2f}, time ratio {secs / PAPER['seconds']:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
