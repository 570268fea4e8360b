"""Point-based registration: Fitzpatrick's expected TRE against Monte Carlo, and outlier handling.

    python benchmarks/point_registration.py [--trials 2000] [--phantom DIR]

1. Expected TRE (Fitzpatrick 1998) vs the RMS TRE observed over noisy trials, for several
   fiducial configurations (ratio observed/predicted; 1 is perfect).
2. One gross outlier among 8 pairs: how often RANSAC (LMedS) and leave-one-out find
   exactly that pair, and the TRE at the centroid against the plain fit (baseline).
3. With --phantom DIR (a `ralpmr phantom` output): 8 landmarks on the true surfaces picked
   as projected pixels + 0.4 px noise, one picked on the wrong structure; error of the
   recovered T_mri_to_camera at the tumour centroid against the expected TRE.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from ralpmr.register.points import expected_tre, fit_transform, register_points
from ralpmr.transforms import apply_transform, make_transform, rotation_angle_deg, rotation_from_euler_deg

T_TRUE = make_transform(rotation_from_euler_deg(25.0, -40.0, 130.0), [12.0, -35.0, 95.0])


def tre_monte_carlo(trials: int, rng) -> None:
    print("1. expected vs observed TRE (per-axis FLE 1 mm, noise on one side)")
    print(f"   {'N':>3} {'extent mm':>16} {'target':>18} {'predicted':>9} {'observed':>9} {'ratio':>6}")
    configs = [
        (4, (25, 25, 5), (0, 0, 60)), (6, (30, 20, 10), (40, 10, 30)),
        (8, (20, 15, 12), (5, 5, 5)), (12, (15, 15, 15), (50, -20, 0)),
    ]
    for n, extent, target in configs:
        src = rng.normal(size=(n, 3)) * extent
        target = np.asarray(target, float)
        sq = np.empty(trials)
        for k in range(trials):
            dst = apply_transform(T_TRUE, src) + rng.normal(size=src.shape)
            err = apply_transform(fit_transform(src, dst), target) - apply_transform(T_TRUE, target)
            sq[k] = err @ err
        pred = expected_tre(src, target, np.sqrt(3.0))
        obs = float(np.sqrt(sq.mean()))
        print(f"   {n:>3} {str(extent):>16} {str(tuple(int(v) for v in target)):>18} {pred:9.3f} {obs:9.3f} {obs / pred:6.3f}")


def outliers(trials: int, rng) -> None:
    print("2. one gross outlier (8-20 mm) among 8 pairs, per-axis noise 0.5 mm")
    found = {"ransac": 0, "loo": 0}
    tre = {"ransac": [], "loo": [], "none": []}
    seconds = {"ransac": 0.0, "loo": 0.0, "none": 0.0}
    for _ in range(trials):
        src = rng.normal(size=(8, 3)) * [30, 22, 14]
        dst = apply_transform(T_TRUE, src) + rng.normal(scale=0.5, size=src.shape)
        bad = int(rng.integers(8))
        direction = rng.normal(size=3)
        dst[bad] += rng.uniform(8, 20) * direction / np.linalg.norm(direction)
        c = src.mean(axis=0)
        for method in tre:
            t0 = time.perf_counter()
            reg = register_points(src, dst, outliers=method)
            seconds[method] += time.perf_counter() - t0
            tre[method].append(np.linalg.norm(apply_transform(reg.T, c) - apply_transform(T_TRUE, c)))
            if method in found and reg.outliers.tolist() == [bad]:
                found[method] += 1
    base = float(np.sqrt(np.mean(np.square(tre["none"]))))
    for method in ("ransac", "loo", "none"):
        rms = float(np.sqrt(np.mean(np.square(tre[method]))))
        rate = f"{found[method] / trials:6.1%}" if method in found else "     -"
        print(f"   {method:>6}: exact outlier found {rate}, RMS TRE at centroid {rms:.3f} mm "
              f"(ratio to plain fit {rms / base:.2f}), {1e3 * seconds[method] / trials:.2f} ms per fit")


def phantom(folder: Path, rng) -> None:
    from ralpmr.io.calibration import load_calibration
    from ralpmr.projection import project_stereo
    from ralpmr.io.point_table import PointTable
    from ralpmr.register.landmarks import LandmarkPairs, register_landmarks
    from ralpmr.stereo.triangulation import triangulate_pixels

    truth = json.loads((folder / "truth" / "truth.json").read_text())
    T_true = np.asarray(truth["T_mri_to_camera"], float)
    cal = load_calibration(folder / "case" / "calibration.json")
    pts = np.vstack([np.load(folder / "truth" / "surfaces" / f"{o}.npy") for o in ("prostate", "bladder", "seminal_vesicles")])
    cam = apply_transform(T_true, pts)
    w, h = cal.image_size
    l, r = project_stereo(cal, cam, "left"), project_stereo(cal, cam, "right")
    ok = np.all((l > 20) & (l < [w - 20, h - 20]) & (r > 20) & (r < [w - 20, h - 20]), axis=1) & (cam[:, 2] > 10)
    pts = pts[ok]
    tumor = np.asarray(truth["tumor_centroid_mri"], float)
    errs, exp, found, shift = [], [], [], []
    for _ in range(50):
        mri = pts[rng.choice(len(pts), 8, replace=False)]
        c = apply_transform(T_true, mri)
        lu = project_stereo(cal, c, "left") + rng.normal(scale=0.4, size=(8, 2))
        ru = project_stereo(cal, c, "right") + rng.normal(scale=0.4, size=(8, 2))
        lu[3] += [60, 0]
        ru[3] += [60, 0]
        X, rp = triangulate_pixels(cal, lu, ru)
        table = PointTable(Path("bench.csv"), np.arange(2, 10), [""] * 8)
        pairs = LandmarkPairs(table, mri + rng.normal(scale=0.4, size=mri.shape), X, rp)
        res = register_landmarks(pairs, tumor_centroid_mri=tumor)
        T = np.asarray(res["T_mri_to_camera"])
        errs.append(np.linalg.norm(apply_transform(T, tumor) - apply_transform(T_true, tumor)))
        exp.append(res["expected_tre_mm_at_tumor"])
        found.append(res["outliers"] == [5])
        shift.append(np.linalg.norm(X[3] - c[3]))
    rms = float(np.sqrt(np.mean(np.square(errs))))
    print("3. phantom landmarks (8 random visible surface points, 0.4 px + 0.4 mm picks, one wrong pick), 50 draws")
    print(f"   RMS TRE at tumour {rms:.2f} mm, median {np.median(errs):.2f}, max {np.max(errs):.2f}; "
          f"mean expected TRE {np.mean(exp):.2f} mm (ratio observed/expected {rms / np.sqrt(np.mean(np.square(exp))):.2f}); "
          f"wrong pick found exactly in {np.mean(found):.0%}")
    shift, found = np.asarray(shift), np.asarray(found)
    gross = shift > 4.0
    print(f"   the 60 px wrong pick moved the landmark {shift.min():.1f}-{shift.max():.1f} mm; found exactly in "
          f"{found[gross].mean():.0%} of the {gross.sum()} draws where it moved > 4 mm, "
          f"{found[~gross].mean() if (~gross).any() else float('nan'):.0%} where ≤ 4 mm (3 mm floor)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=2000)
    ap.add_argument("--phantom", type=Path, help="a `ralpmr phantom` output folder")
    args = ap.parse_args()
    logging.getLogger("ralpmr").setLevel(logging.ERROR)  # the per-draw outlier warnings
    rng = np.random.default_rng(0)
    tre_monte_carlo(args.trials, rng)
    outliers(max(args.trials // 10, 50), rng)
    if args.phantom:
        phantom(args.phantom, rng)


if __name__ == "__main__":
    main()
