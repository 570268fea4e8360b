"""Stereo reconstruction: seconds per step and accuracy, beside a bare OpenCV SGBM in the same run.

    python benchmarks/stereo.py [--phantom DIR] [--seed 3] [--repeat 5]
    python benchmarks/stereo.py --dbscan [--case cases/demo] [--repeat 5]

Uses the phantom's 1280×1024 intra-operative pair (``DIR/case/intraop``; generated
with ``make_phantom(seed)`` in a temporary folder when no ``--phantom`` is given)
and its true depth ``DIR/truth/depth_left.npy``.  Prints, for ``reconstruct_stereo``
with default settings and for the plain OpenCV baseline (full-resolution rectify +
SGBM over 320 disparities [-160, 160] + ``reprojectImageTo3D``): median seconds over
``--repeat`` runs, and median / p95 |depth error| and % within 1 mm at every 5th
pixel; then the time ratio and the paper's 10.6 s per frame.

``--dbscan`` compares the clean-up's DBSCAN backends on the points it clusters in a real
run (the demo case's pair and the open-CAS liver pair): the scipy one
(:func:`ralpmr.stereo.cleanup.dbscan_labels`), scikit-learn's ``DBSCAN`` and Open3D's
``cluster_dbscan``: median seconds, the points each keeps, and the difference between
the kept sets.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from ralpmr.io.calibration import load_calibration, stereo_rectify  # noqa: E402
from ralpmr.io.images import load_stereo_pair  # noqa: E402
from ralpmr.stereo.reconstruct import ReconstructionParams, reconstruct_stereo  # noqa: E402
from ralpmr.stereo.rectify import compute_rectification, sample_grid  # noqa: E402

PAPER_SECONDS_PER_FRAME = 10.6


def opencv_baseline(left_rgb, right_rgb, calib):
    """Full-resolution rectify + SGBM (MODE_SGBM, −160..160) + reproject. Returns (seconds, disparity, rect)."""
    t0 = time.perf_counter()
    R1, R2, P1, P2, Q, *_ = stereo_rectify(calib)
    m1 = cv2.initUndistortRectifyMap(calib.left.K, calib.left.dist, R1, P1, calib.image_size, cv2.CV_16SC2)
    m2 = cv2.initUndistortRectifyMap(calib.right.K, calib.right.dist, R2, P2, calib.image_size, cv2.CV_16SC2)
    gl = cv2.remap(cv2.cvtColor(left_rgb, cv2.COLOR_RGB2GRAY), m1[0], m1[1], cv2.INTER_LINEAR)
    gr = cv2.remap(cv2.cvtColor(right_rgb, cv2.COLOR_RGB2GRAY), m2[0], m2[1], cv2.INTER_LINEAR)
    b = 5
    sgbm = cv2.StereoSGBM_create(
        minDisparity=-160,
        numDisparities=320,
        blockSize=b,
        P1=8 * b * b,
        P2=32 * b * b,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=32,
        mode=cv2.STEREO_SGBM_MODE_SGBM,
    )
    disp = sgbm.compute(gl, gr).astype(np.float32) / 16.0
    cv2.reprojectImageTo3D(disp, Q)
    return time.perf_counter() - t0, disp


def baseline_depth_error(disp, calib, depth_true, step=5):
    """|z error| of the bare SGBM at every *step*-th left pixel (no clean-up), via the same grid mapping."""
    rect = compute_rectification(calib, 1.0)
    pixels, rectified = sample_grid(calib, rect, step)
    d = disp.copy()
    d[d < -160] = np.nan
    cols = len(np.arange(step // 2, calib.image_size[0], step))
    dd = cv2.remap(d, rectified[:, 0].reshape(-1, cols), rectified[:, 1].reshape(-1, cols), cv2.INTER_NEAREST).ravel()
    ok = np.isfinite(dd) & (dd > 0)
    hom = np.column_stack([rectified.astype(float), dd, np.ones(len(dd))]) @ rect.Q.T
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (hom[:, :3] / hom[:, 3:4] @ rect.R1)[:, 2]
    px = pixels.astype(int)
    zt = depth_true[px[:, 1], px[:, 0]]
    e = np.abs(z - zt)[ok & np.isfinite(zt)]
    return e, ok.mean()


def stats(e):
    return f"median {np.median(e):.3f} mm, p95 {np.percentile(e, 95):.3f} mm, within 1 mm {100 * np.mean(e < 1):.1f} %"


def _opencas_pair():
    from ralpmr.io.calibration import CameraIntrinsics, StereoCalibration

    shared = Path(os.environ.get("RALPMR_SHARED_DATA", REPO.parent / "shared" / "data"))
    d = shared / "opencas-stereo-liver-ct" / "Stereo_SD_d_complete_22"
    p = "Stereo_SD_d_complete_22_"
    T = np.loadtxt(d / "calib.l2r.txt")
    left_k = CameraIntrinsics(np.loadtxt(d / "calib.left.intrinsics.txt"), np.loadtxt(d / "calib.left.distortion.txt"))
    right_k = CameraIntrinsics(
        np.loadtxt(d / "calib.right.intrinsics.txt"), np.loadtxt(d / "calib.right.distortion.txt")
    )
    calib = StereoCalibration((720, 576), left_k, right_k, T[:3, :3], T[:3, 3])
    return (*load_stereo_pair(d / f"{p}IMG_left.bmp", d / f"{p}IMG_right.bmp", calib), calib)


def _clustered_points(left, right, calib) -> tuple[np.ndarray, float, int, float]:
    """The points the clean-up hands to DBSCAN in a default reconstruction, with its eps, min_samples, fraction."""
    from ralpmr.stereo import reconstruct as rec_module

    seen = {}
    real = rec_module.dbscan_mask

    def spy(points, eps, min_samples, fraction, backend="scipy", grid=None):
        seen.update(points=points.copy(), eps=eps, min_samples=min_samples, fraction=fraction)
        return real(points, eps, min_samples, fraction, backend, grid)

    rec_module.dbscan_mask = spy
    try:
        reconstruct_stereo(left, right, calib, ReconstructionParams())
    finally:
        rec_module.dbscan_mask = real
    return seen["points"], seen["eps"], seen["min_samples"], seen["fraction"]


def _open3d_mask(points, eps, min_samples, fraction):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    labels = np.asarray(pcd.cluster_dbscan(eps=float(eps), min_points=int(min_samples)))
    good = labels >= 0
    ids, counts = np.unique(labels[good], return_counts=True)
    return np.isin(labels, ids[counts >= max(min_samples, fraction * len(points))])


def _compare_backends(name: str, pts, eps: float, k: int, frac: float, repeat: int) -> None:
    from ralpmr.stereo.cleanup import dbscan_mask

    runs = {
        "scipy (ours)": lambda: dbscan_mask(pts, eps, k, frac, "scipy")[0],
        "scikit-learn": lambda: dbscan_mask(pts, eps, k, frac, "sklearn")[0],
        "Open3D": lambda: _open3d_mask(pts, eps, k, frac),
    }
    print(f"\n{name}: {len(pts)} points into DBSCAN (eps {eps:.3f} mm, min_samples {k})")
    ref = None
    for label, fn in runs.items():
        mask = fn()
        cpu, wall = [], []
        for _ in range(repeat):
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            cpu.append(time.process_time() - c0)
            wall.append(time.perf_counter() - t0)
        ref = mask if ref is None else ref
        print(
            f"  {label:14s} {statistics.median(cpu) * 1e3:7.1f} ms CPU, {statistics.median(wall) * 1e3:7.1f} ms wall, "
            f"kept {int(mask.sum())}, differs from ours in {int((mask != ref).sum())} points"
        )


def dbscan_comparison(case: Path, repeat: int) -> None:
    import open3d  # noqa: F401  (imported before timing, as in a capture)
    import sklearn.cluster  # noqa: F401

    calib = load_calibration(case / "calibration.json")
    demo = (*load_stereo_pair(case / "intraop" / "left.png", case / "intraop" / "right.png", calib), calib)
    for name, (left, right, cal) in (("demo", demo), ("open-CAS liver", _opencas_pair())):
        _compare_backends(name, *_clustered_points(left, right, cal), repeat)
    print(f"\nload average {os.getloadavg()[0]:.1f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--phantom", type=Path, help="phantom folder (case/ + truth/); default: generate one")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--dbscan", action="store_true", help="compare the DBSCAN backends instead")
    ap.add_argument("--case", type=Path, default=REPO / "cases" / "demo", help="case for --dbscan")
    args = ap.parse_args(argv)
    if args.dbscan:
        dbscan_comparison(args.case, args.repeat)
        return 0
    tmp = None
    root = args.phantom
    if root is None:
        from ralpmr.phantom import make_phantom

        tmp = tempfile.TemporaryDirectory()
        root = Path(tmp.name)
        print(f"generating phantom seed {args.seed} ...", flush=True)
        make_phantom(root, seed=args.seed)
    calib = load_calibration(root / "case" / "calibration.json")
    left, right = load_stereo_pair(
        root / "case" / "intraop" / "left.png", root / "case" / "intraop" / "right.png", calib
    )
    depth = np.load(root / "truth" / "depth_left.npy")
    print(f"pair {calib.image_size[0]}x{calib.image_size[1]}, {cv2.getNumThreads()} OpenCV threads")

    params = ReconstructionParams()
    reconstruct_stereo(left, right, calib, params)  # warm-up: rectification maps, imports
    opencv_baseline(left, right, calib)
    ours, base, steps, cpu_ours, cpu_base = [], [], {}, [], []
    for _ in range(args.repeat):
        # Interleaved so both see the same machine load; CPU seconds (all threads) are less load-dependent.
        c0 = time.process_time()
        rec = reconstruct_stereo(left, right, calib, params)
        cpu_ours.append(time.process_time() - c0)
        ours.append(rec.timings_s["total"])
        for k, v in rec.timings_s.items():
            steps.setdefault(k, []).append(v)
        c0 = time.process_time()
        t, disp = opencv_baseline(left, right, calib)
        cpu_base.append(time.process_time() - c0)
        base.append(t)
    px = rec.pixels.astype(int)
    e = np.abs(rec.points[:, 2] - depth[px[:, 1], px[:, 0]])
    e = e[np.isfinite(e)]
    eb, vb = baseline_depth_error(disp, calib, depth)

    print("\nreconstruct_stereo (defaults), median seconds per step:")
    for k, v in steps.items():
        print(f"  {k:10s} {statistics.median(v):.3f} s")
    print(
        f"  points {len(rec.points)}, triangles {len(rec.faces)}, valid fraction {rec.valid_fraction:.3f}, "
        f"searched disparities {rec.disparity_range_px[0]:.0f}..{rec.disparity_range_px[1]:.0f} px"
    )
    print(f"  depth error: {stats(e)}")
    print("\nOpenCV baseline (full-res rectify + SGBM −160..160 + reproject):")
    print(f"  total      {statistics.median(base):.3f} s")
    print(
        f"CPU seconds (all threads): reconstruct {statistics.median(cpu_ours):.3f} s, baseline {statistics.median(cpu_base):.3f} s, "
        f"ratio {statistics.median(cpu_ours) / statistics.median(cpu_base):.2f}"
    )
    print(f"  depth error at every 5th pixel, no clean-up ({100 * vb:.1f} % matched): {stats(eb)}")
    ratio = statistics.median(ours) / statistics.median(base)
    print(f"\nratio reconstruct / baseline (wall): {ratio:.2f}  (target ≤ 1.0)")
    print(
        f"paper: {PAPER_SECONDS_PER_FRAME} s per frame (reconstruction + meshing + noise removal); "
        f"ours {statistics.median(ours):.3f} s = {PAPER_SECONDS_PER_FRAME / statistics.median(ours):.0f}x faster"
    )
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
