"""Benchmark of the landmark-free registration (``ralpmr.register``) against ICP and CPD.

Usage::

    python benchmarks/registration.py [--phantom DIR [DIR ...]] [--n 10] [--noise-seeds 3]
                                      [--outliers 0 0.2 0.4] [--cpd-n 3]

Phantom part: the data are the phantom's true left depth map back-projected on every
4th pixel (prostate, bladder, urethra, bundles and the tissue bed around them) with
1 mm Gaussian noise and 0 / 20 / 40 % uniform outliers; the model is the true prostate
surface (LPS).  Each of N starts is the truth perturbed by a random rotation of up to
25° about the prostate centre and a random shift of up to 15 mm; each outlier level is
repeated for ``--noise-seeds`` draws of the noise and outliers.  Every method starts
from the same pose on the same inputs:

* ``fuzzy``          — ``register_surface`` (prostate only),
* ``fuzzy+context``  — the same with the bladder, seminal vesicles, urethra and
  neurovascular bundles as context surfaces,
* ``icp``            — Open3D robust (Tukey) point-to-plane ICP, coarse to fine,
* ``cpd``            — probreg rigid CPD with scale updates (``update_scale=False``
  stalls: its σ² update is wrong without scale), if probreg is installed.

Success: rotation error < 2° and translation error at the prostate centroid < 2 mm.
Reported: success rate, median rotation / translation error, median TRE at the tumour
centroid, median mean residual, median wall and CPU seconds; and the ratio of seconds
against the ICP baseline measured in the same run.

Deformation part (``--bump-seeds``): synthetic glands (``make_problem``, 0.3 mm noise) whose front
is pushed out by a 1.5 mm Gaussian bump (8 mm wide; ``add_front_bump``), registered from the truth:
how far the rigid pose moves to absorb it (with and without the polish), and what the optional
non-rigid refinement recovers (residual before / after, bump height at its centre).

Similarity part (``--similarity-n``): the first phantom's model shrunk by 1/1.06, registered in
similarity mode from the same kind of starts (scale recovered, rotation with and without the polish).

Surgical part (``--scene surgical``): realistic views — ``ralpmr phantom DIR --seed N --scene surgical``
(instruments, a fat pad over the apex side, the gland compressed with a retraction bump, haze) —
run through the capture's own reconstruct → scene understanding → registration
(``ralpmr.pipeline.capture.register_capture``, with the case's ``preop/``; run ``ralpmr preop DIR/case``
first).  Per case: rotation error against the true pose, tumour TRE at the *displaced* tumour
(``truth.json`` ``tumor_centroid_camera``), status, predicted TRE; counted as right (rotation ≤ 3°
and TRE ≤ 2 mm), flagged (``failed``) and wrong but ok (ok with rotation > 5° or TRE > 3 mm), and
whether the predicted TRE bounds the true one.  Beside it: Open3D robust ICP from the same prior
(``initial_transform``) on the same masked points, and the instrument-mask IoU against
``truth/labels_left.png`` (scoring only).  ``--surgical-dirs`` names the phantom folders (made
once; ~20 s CPU each).

Real-data part: the open-CAS liver pair — the CT surface is in the left camera frame
(truth = identity); the stereo reconstruction of the pair (``reconstruct_stereo``) is
the data; starts are identity perturbed by 5–20° / 5–10 mm; reported: how close to
identity each method returns.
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
SHARED = Path(os.environ.get("RALPMR_SHARED_DATA", REPO.parent / "shared" / "data"))
sys.path.insert(0, str(REPO / "src"))

from ralpmr.register import (  # noqa: E402
    AcceptanceOptions,
    NonRigidOptions,
    PolishOptions,
    RegistrationOptions,
    ScheduleOptions,
    register_surface,
    surface_residuals,
    transform_errors,
)
from ralpmr.geometry import vertex_normals  # noqa: E402
from ralpmr.phantom.registration_problems import (  # noqa: E402
    add_front_bump,
    make_problem,
    perturb_transform,
    phantom_problem,
)
from ralpmr.transforms import apply_transform, make_transform  # noqa: E402

#: The fuzzy levels alone: without the polish they must converge tightly themselves (the defaults
#: stop them at 0.2-0.3 deg/mm and leave the last fraction of a degree to the polish).
NO_POLISH = dict(polish=PolishOptions(enabled=False),
                 schedule=ScheduleOptions(step_tolerance=0.02, coarse_step_tolerance=0.02))

CONTEXT = ("bladder", "seminal_vesicles", "urethra", "nvb_left", "nvb_right")


# ----------------------------------------------------------------------------- baselines


def icp_open3d(model, model_normals, data, T0, scales=((4.0, 10.0), (2.0, 5.0), (1.5, 2.5))):
    """Open3D robust point-to-plane ICP (Tukey loss), coarse to fine, from *T0*."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model))
    src.normals = o3d.utility.Vector3dVector(model_normals)
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(data))
    T = np.asarray(T0, float)
    for voxel, dist in scales:
        s, t = src.voxel_down_sample(voxel), tgt.voxel_down_sample(voxel)
        t.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
        t.orient_normals_towards_camera_location(np.zeros(3))
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist / 2))
        T = reg.registration_icp(s, t, dist, T, est, reg.ICPConvergenceCriteria(max_iteration=40)).transformation
    return np.asarray(T)


def cpd_probreg(model, data, T0, n_points=1500, rng=None):
    """probreg rigid CPD (with scale updates) from *T0*, both clouds subsampled to *n_points*."""
    from probreg import cpd

    rng = rng or np.random.default_rng(0)
    src = apply_transform(T0, model[rng.choice(len(model), min(n_points, len(model)), replace=False)])
    tgt = data[rng.choice(len(data), min(n_points, len(data)), replace=False)]
    tf, _, _ = cpd.registration_cpd(src, tgt, tf_type_name="rigid", update_scale=True, w=0.3, maxiter=60)
    D = make_transform(np.asarray(tf.rot), np.asarray(tf.t), float(tf.scale))
    return D @ T0


# ----------------------------------------------------------------------------- phantom


def _have(module: str) -> bool:
    try:
        __import__(module)
        return True
    except ImportError:
        return False


def run_phantom(phantom_dir: Path, n: int, outliers, cpd_n: int, noise_seeds: int = 1, only=None) -> None:
    methods = ["fuzzy", "fuzzy+context", "icp"] + (["cpd"] if _have("probreg") and cpd_n > 0 else [])
    if only:
        methods = [m for m in methods if m in only or m == "icp"]
    if "cpd" not in methods:
        print("(probreg not installed or --cpd-n 0: CPD column skipped; `pip install probreg --no-deps`)")
    print(f"\nphantom {phantom_dir} — {n} starts × {noise_seeds} noise draws per outlier level, "
          f"up to 25° / 15 mm off the truth")
    header = (f"{'outliers':>8} {'method':>14} {'success':>8} {'rot° med':>9} {'rot° max':>9} {'t mm med':>9} "
              f"{'TRE med':>8} {'TRE p90':>8} {'resid':>6} {'wall s':>7} {'cpu s':>6} {'×icp':>6}")
    print(header)
    for of in outliers:
        rows: dict[str, list] = {}
        for noise_seed in range(noise_seeds):
            P = phantom_problem(phantom_dir, noise_seed, outlier_fraction=of, context_organs=CONTEXT)
            rng = np.random.default_rng(1000 + int(of * 100))
            pivot = apply_transform(P["T_true"], P["center_mri"])
            starts = [perturb_transform(P["T_true"], pivot, rng.uniform(0, 25), rng.uniform(0, 15), rng) for _ in range(n)]
            region = None
            for method in methods:
                for i, T0 in enumerate(starts):
                    if method == "cpd" and (i >= cpd_n or noise_seed > 0):
                        break
                    t0, c0 = time.perf_counter(), time.process_time()
                    if method.startswith("fuzzy"):
                        ctx = method.endswith("context")
                        r = register_surface(P["model_points"], P["model_normals"], P["data_points"], T_init=T0,
                                             data_pixels=P["data_pixels"], image_size=P["image_size"], K=P["K"],
                                             context_points=P["context_points"] if ctx else None,
                                             context_normals=P["context_normals"] if ctx else None)
                        T = r.T_mri_to_camera
                        status = r.status
                    else:
                        if region is None:
                            from ralpmr.register import select_central_region

                            region = P["data_points"][select_central_region(
                                P["data_points"], pixels=P["data_pixels"], image_size=P["image_size"])]
                        if method == "icp":
                            T = icp_open3d(P["model_points"], P["model_normals"], region, T0)
                        else:
                            T = cpd_probreg(P["model_points"], region, T0, rng=np.random.default_rng(i))
                        status = "ok"
                    sec, cpu = time.perf_counter() - t0, time.process_time() - c0
                    rot, t = transform_errors(T, P["T_true"], P["center_mri"])
                    tre = transform_errors(T, P["T_true"], P["tumour_mri"])[1]
                    res = surface_residuals(T, P["model_points"], P["model_normals"], P["data_points"][::7])
                    rows.setdefault(method, []).append(
                        (rot, t, tre, float(np.mean(res[res < 3.0])) if (res < 3.0).any() else np.nan, sec,
                         status == "ok", cpu))
        icp_sec = np.median(np.array(rows["icp"])[:, 4])
        for method, a in rows.items():
            a = np.array(a, dtype=float)
            ok = (a[:, 0] < 2.0) & (a[:, 1] < 2.0)
            # A failed status on a wrong pose is the safe outcome; an ok status on a wrong pose is not.
            wrong_ok = (~ok & (a[:, 5] > 0)).sum()
            print(f"{of:>8.0%} {method:>14} {ok.mean():>7.0%} {np.median(a[:, 0]):>9.2f} {a[:, 0].max():>9.2f} "
                  f"{np.median(a[:, 1]):>9.2f} {np.median(a[:, 2]):>8.2f} {np.percentile(a[:, 2], 90):>8.2f} "
                  f"{np.nanmedian(a[:, 3]):>6.2f} {np.median(a[:, 4]):>7.2f} {np.median(a[:, 6]):>6.2f} "
                  f"{np.median(a[:, 4]) / icp_sec:>6.1f}   (n={len(a)}, status ok {a[:, 5].mean():.0%}, "
                  f"wrong but ok {wrong_ok})")


# ----------------------------------------------------------------------------- surgical views


def surgical_case(phantom_dir: Path) -> dict:
    """One surgical phantom through the capture's reconstruct → segment → register, scored against its truth."""
    import json

    import cv2

    from ralpmr.pipeline.capture import register_capture
    from ralpmr.io.calibration import load_calibration
    from ralpmr.register.prior import initial_transform
    from ralpmr.pipeline.records import load_preop
    from ralpmr.io.images import load_stereo_pair
    from ralpmr.stereo.reconstruct import reconstruct_stereo
    from ralpmr.stereo.segment import mask_iou
    from ralpmr.transforms import rotation_angle_deg

    case = phantom_dir / "case"
    truth = json.loads((phantom_dir / "truth" / "truth.json").read_text())
    calib = load_calibration(case / "calibration.json")
    left, right = load_stereo_pair(case / "intraop" / "left.png", case / "intraop" / "right.png", calib)
    preop = load_preop(case / "preop")
    t0 = time.perf_counter()
    rec = reconstruct_stereo(left, right, calib)
    t_rec = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    result, masks, masked_points, seg_s = register_capture(preop, rec, left, calib)
    t_reg, cpu_reg = time.perf_counter() - t0, time.process_time() - c0
    T_true = np.asarray(truth["T_mri_to_camera"], float)
    tumour_mri = np.asarray(truth["tumor_centroid_mri"], float)
    tumour_cam = np.asarray(truth.get("tumor_centroid_camera", apply_transform(T_true, tumour_mri)), float)

    def errors(T):
        return (rotation_angle_deg(T[:3, :3], T_true[:3, :3]),
                float(np.linalg.norm(apply_transform(T, tumour_mri) - tumour_cam)))

    rot, tre = errors(result.T_mri_to_camera)
    labels = cv2.imread(str(phantom_dir / "truth" / "labels_left.png"), cv2.IMREAD_GRAYSCALE)
    ij = np.round(rec.pixels).astype(int)
    keep = ~masks.excluded[ij[:, 1], ij[:, 0]]
    data = rec.points[keep]
    m, n = preop.prostate_points, preop.prostate_normals
    t0 = time.perf_counter()
    T_icp = icp_open3d(m, n, data, initial_transform(m, n, data))
    t_icp = time.perf_counter() - t0
    rot_icp, tre_icp = errors(T_icp)
    return {"case": phantom_dir.name, "status": result.status, "reason": result.reason, "rotation_deg": rot,
            "tre_mm": tre, "predicted_tre_mm": result.predicted_tre_mm, "confidence": result.confidence,
            "predicted_rotation_deg": result.predicted_rotation_deg,
            "confidence_parts": {k: v for k, v in result.extras.get("confidence", {}).items() if k != "probes"},
            "instrument_iou": mask_iou(masks.instrument, labels == 2), "fat_iou": mask_iou(masks.fat, labels == 3),
            "reconstruct_s": t_rec, "register_s": t_reg, "register_cpu_s": cpu_reg, "segment_s": seg_s,
            "icp_rotation_deg": rot_icp, "icp_tre_mm": tre_icp, "icp_s": t_icp}


def run_surgical(dirs, verbose: bool = False) -> list[dict]:
    print(f"\nsurgical views — {len(dirs)} phantoms (capture pipeline: reconstruct → scene understanding → "
          "registration); right = rot ≤ 3° and TRE ≤ 2 mm at the displaced tumour; wrong = rot > 5° or TRE > 3 mm")
    print(f"{'case':>10} {'status':>7} {'rot°':>6} {'TRE':>6} {'pred':>6} {'conf':>5} {'inst IoU':>8} "
          f"{'reg s':>6} {'cpu s':>6} {'ICP rot°':>8} {'ICP TRE':>8}  reason")
    rows = []
    for d in dirs:
        r = surgical_case(Path(d))
        rows.append(r)
        pred = r["predicted_tre_mm"] if r["predicted_tre_mm"] is not None else float("nan")
        conf = r["confidence"] if r["confidence"] is not None else float("nan")
        print(f"{r['case']:>10} {r['status']:>7} {r['rotation_deg']:>6.2f} {r['tre_mm']:>6.2f} {pred:>6.2f} "
              f"{conf:>5.2f} {r['instrument_iou']:>8.3f} {r['register_s']:>6.2f} {r['register_cpu_s']:>6.2f} "
              f"{r['icp_rotation_deg']:>8.2f} "
              f"{r['icp_tre_mm']:>8.2f}  {r['reason'][:90]}", flush=True)
        if verbose:
            cp = r["confidence_parts"]
            print(f"{'':>10} predicted rotation {r['predicted_rotation_deg']}, covariance TRE/rot "
                  f"{cp.get('covariance_tre_mm')}/{cp.get('covariance_rotation_deg')}, ambiguity TRE/rot "
                  f"{cp.get('ambiguity_tre_mm')}/{cp.get('ambiguity_rotation_deg')}, hops {cp.get('basin_hops')}")
    a = rows
    right = [r["rotation_deg"] <= 3 and r["tre_mm"] <= 2 for r in a]
    wrong = [r["rotation_deg"] > 5 or r["tre_mm"] > 3 for r in a]
    ok = [r["status"] == "ok" for r in a]
    right_ok = sum(x and o for x, o in zip(right, ok))
    flagged = sum(not o for o in ok)
    wrong_ok = sum(w and o for w, o in zip(wrong, ok))
    bound = [r["predicted_tre_mm"] is not None and r["predicted_tre_mm"] >= r["tre_mm"] for r in a]
    icp_right = sum(r["icp_rotation_deg"] <= 3 and r["icp_tre_mm"] <= 2 for r in a)
    icp_wrong = sum(r["icp_rotation_deg"] > 5 or r["icp_tre_mm"] > 3 for r in a)
    print(f"fuzzy + scene understanding: right (and ok) {right_ok}/{len(a)}, flagged {flagged}, "
          f"wrong but ok {wrong_ok}; poses right regardless of status {sum(right)}/{len(a)}; "
          f"predicted TRE ≥ true TRE in {sum(bound)}/{len(a)}")
    print(f"Open3D robust ICP from the same prior (no failure test: every pose counts as ok): right {icp_right}/{len(a)}, "
          f"wrong {icp_wrong}; median {np.median([r['icp_s'] for r in a]):.2f} s")
    print(f"instrument-mask IoU median {np.median([r['instrument_iou'] for r in a]):.3f} "
          f"(min {min(r['instrument_iou'] for r in a):.3f}); fat IoU median {np.median([r['fat_iou'] for r in a]):.3f}; "
          f"registration median {np.median([r['register_s'] for r in a]):.2f} s "
          f"({np.median([r['register_cpu_s'] for r in a]):.2f} s of CPU) "
          f"(segmentation {np.median([r['segment_s'] for r in a]):.2f} s), "
          f"reconstruct {np.median([r['reconstruct_s'] for r in a]):.2f} s")
    return rows


# ----------------------------------------------------------------------------- deformation


def run_deformation(n_seeds: int, height_mm: float = 1.5) -> None:
    print(f"\ndeformed gland: {height_mm} mm bump on the front, {n_seeds} synthetic problems, started at the truth")
    print(f"{'variant':>22} {'rot° med':>9} {'rot° max':>9} {'TRE med':>8} {'TRE max':>8} "
          f"{'resid before':>13} {'after':>6} {'bump at centre':>15}")
    rows: dict[str, list] = {}
    for seed in range(n_seeds):
        P = make_problem(seed, noise_mm=0.3, outlier_fraction=0.0)
        data, bump, front = add_front_bump(P, height_mm)
        kw = dict(T_init=P["T_true"], data_pixels=P["data_pixels"], image_size=P["image_size"], K=P["K"])
        for name, opts in (("rigid (default)", RegistrationOptions(nonrigid=NonRigidOptions(enabled=True))),
                           ("rigid, no polish", RegistrationOptions(**NO_POLISH,
                                                                    nonrigid=NonRigidOptions(enabled=True)))):
            r = register_surface(P["model_points"], P["model_normals"], data, options=opts, **kw)
            rot, _ = transform_errors(r.T_mri_to_camera, P["T_true"], P["center_mri"])
            tre = transform_errors(r.T_mri_to_camera, P["T_true"], P["tumour_mri"])[1]
            nr = r.nonrigid
            rows.setdefault(name, []).append((rot, tre, nr.mean_residual_before_mm if nr else np.nan,
                                              nr.mean_residual_after_mm if nr else np.nan,
                                              nr.displacement_at(front[None])[0] if nr else np.nan))
    for name, a in rows.items():
        a = np.array(a, dtype=float)
        print(f"{name:>22} {np.median(a[:, 0]):>9.2f} {a[:, 0].max():>9.2f} {np.median(a[:, 1]):>8.2f} "
              f"{a[:, 1].max():>8.2f} {np.nanmedian(a[:, 2]):>13.2f} {np.nanmedian(a[:, 3]):>6.2f} "
              f"{np.nanmedian(a[:, 4]):>15.2f}")


# ----------------------------------------------------------------------------- similarity


def run_similarity(phantom_dir: Path, n: int, scale: float = 1.06, outlier_fraction: float = 0.2) -> None:
    """Similarity mode: the model shrunk by 1/scale about the gland centre, the truth scales it back."""
    P = phantom_problem(phantom_dir, 0, outlier_fraction=outlier_fraction)
    c = P["center_mri"]
    model = (P["model_points"] - c) / scale + c
    T_true = P["T_true"] @ make_transform(np.eye(3) * scale, c - scale * c)
    rng = np.random.default_rng(4)
    pivot = apply_transform(T_true, c)
    starts = [perturb_transform(T_true, pivot, rng.uniform(0, 25), rng.uniform(0, 15), rng) for _ in range(n)]
    print(f"\nsimilarity mode on {phantom_dir}: model scaled by 1/{scale}, {outlier_fraction:.0%} outliers, "
          f"{n} starts up to 25° / 15 mm off")
    for name, opts in (("default", RegistrationOptions()),
                       ("fuzzy levels only", RegistrationOptions(**NO_POLISH))):
        a = []
        for T0 in starts:
            r = register_surface(model, P["model_normals"], P["data_points"], T_init=T0, similarity=True,
                                 data_pixels=P["data_pixels"], image_size=P["image_size"], K=P["K"], options=opts)
            a.append((*transform_errors(r.T_mri_to_camera, T_true, c), r.scale, r.seconds))
        a = np.array(a)
        ok = (a[:, 0] < 2.0) & (a[:, 1] < 2.0)
        print(f"  {name:>18}: success {ok.mean():.0%}; rot° median {np.median(a[:, 0]):.2f} max {a[:, 0].max():.2f}; "
              f"t mm max {a[:, 1].max():.2f}; scale {a[:, 2].min():.3f}–{a[:, 2].max():.3f} (truth {scale}); "
              f"{np.median(a[:, 3]):.2f} s")


# ----------------------------------------------------------------------------- open-CAS liver


def _load_opencas():
    import cv2

    from ralpmr.io.calibration import CameraIntrinsics, StereoCalibration

    root = SHARED / "opencas-stereo-liver-ct" / "Stereo_SD_d_complete_22"
    if not root.is_dir():
        return None
    Kl, Kr = np.loadtxt(root / "calib.left.intrinsics.txt"), np.loadtxt(root / "calib.right.intrinsics.txt")
    dl, dr = np.loadtxt(root / "calib.left.distortion.txt"), np.loadtxt(root / "calib.right.distortion.txt")
    l2r = np.loadtxt(root / "calib.l2r.txt")
    left = cv2.cvtColor(cv2.imread(str(root / "Stereo_SD_d_complete_22_IMG_left.bmp")), cv2.COLOR_BGR2RGB)
    right = cv2.cvtColor(cv2.imread(str(root / "Stereo_SD_d_complete_22_IMG_right.bmp")), cv2.COLOR_BGR2RGB)
    h, w = left.shape[:2]
    calib = StereoCalibration((w, h), CameraIntrinsics(Kl, dl), CameraIntrinsics(Kr, dr), l2r[:3, :3], l2r[:3, 3])
    import trimesh

    mesh = trimesh.load(root / "Stereo_SD_d_complete_22_CT_cut.stl", process=True)
    V, F = np.asarray(mesh.vertices, float), np.asarray(mesh.faces)
    N = vertex_normals(V, F)
    # An open surface cut to the visible region: its outward side is the one facing the camera.
    if np.mean(np.einsum("ij,ij->i", N, V)) > 0:
        N = -N
    return left, right, calib, V, N


def run_liver(n: int) -> None:
    loaded = _load_opencas()
    if loaded is None:
        print("\nopen-CAS liver: shared data not available, skipped")
        return
    left, right, calib, V, N = loaded  # no evaluation mask: the registration gets what a user has
    from ralpmr.stereo.reconstruct import ReconstructionParams, reconstruct_stereo

    rec = reconstruct_stereo(left, right, calib, ReconstructionParams(step=2))
    d = rec.points[(rec.points[:, 2] > 40) & (rec.points[:, 2] < 70)]
    print(f"\nopen-CAS liver: {len(V)} CT vertices, {len(d)} stereo points (z 40–70 mm); truth = identity")
    res0 = surface_residuals(np.eye(4), V, N, d)
    print(f"  residual at identity: mean {res0[res0 < 5].mean():.2f} mm, median {np.median(res0):.2f} mm")
    opts = RegistrationOptions(central_fraction=1.0,
                               acceptance=AcceptanceOptions(max_prior_deviation_deg=180.0, min_coverage=0.3))
    rng = np.random.default_rng(7)
    pivot = V.mean(axis=0)
    rows = {"fuzzy": [], "icp": []}
    for _ in range(n):
        T0 = perturb_transform(np.eye(4), pivot, rng.uniform(5, 20), rng.uniform(5, 10), rng)
        t0 = time.perf_counter()
        r = register_surface(V, N, d, T_init=T0, K=calib.left.K, image_size=calib.image_size, options=opts)
        rows["fuzzy"].append((*transform_errors(r.T_mri_to_camera, np.eye(4), pivot), time.perf_counter() - t0,
                              r.mean_residual_mm))
        t0 = time.perf_counter()
        T = icp_open3d(V, N, d, T0)
        res = surface_residuals(T, V, N, d)
        rows["icp"].append((*transform_errors(T, np.eye(4), pivot), time.perf_counter() - t0,
                            float(res[res < 3].mean()) if (res < 3).any() else np.nan))
    print(f"  {n} starts 5–20° / 5–10 mm off identity:")
    for method, a in rows.items():
        a = np.array(a)
        ok = (a[:, 0] < 2.0) & (a[:, 1] < 2.0)
        print(f"  {method:>6}: within 2°/2 mm {ok.mean():.0%}; rot° median {np.median(a[:, 0]):.2f} max {a[:, 0].max():.2f}; "
              f"t mm median {np.median(a[:, 1]):.2f} max {a[:, 1].max():.2f}; resid {np.nanmedian(a[:, 3]):.2f} mm; "
              f"{np.median(a[:, 2]):.2f} s")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--phantom", type=Path, nargs="+",
                    help="phantom folders (ralpmr phantom OUT --seed S); default: make one (seed 3)")
    ap.add_argument("--noise-seeds", type=int, default=3, help="noise/outlier draws per outlier level (default %(default)s)")
    ap.add_argument("--n", type=int, default=10, help="random starts per outlier level (default %(default)s)")
    ap.add_argument("--outliers", type=float, nargs="+", default=[0.0, 0.2, 0.4])
    ap.add_argument("--cpd-n", type=int, default=3, help="starts run with CPD per level (slow; default %(default)s)")
    ap.add_argument("--liver-n", type=int, default=5)
    ap.add_argument("--bump-seeds", type=int, default=6, help="deformed synthetic glands (0: skip)")
    ap.add_argument("--similarity-n", type=int, default=6, help="similarity-mode starts on the first phantom (0: skip)")
    ap.add_argument("--skip-phantom", action="store_true")
    ap.add_argument("--methods", nargs="+", help="subset of fuzzy, fuzzy+context, cpd (icp always runs: the baseline)")
    ap.add_argument("--scene", choices=("clean", "surgical"), default="clean",
                    help="surgical: only the surgical-view part, on --surgical-dirs")
    ap.add_argument("-v", "--verbose", action="store_true", help="surgical: print the parts of each prediction")
    ap.add_argument("--surgical-dirs", type=Path, nargs="+", default=[],
                    help="surgical phantoms (ralpmr phantom DIR --seed N --scene surgical; ralpmr preop DIR/case)")
    args = ap.parse_args(argv)
    if args.scene == "surgical":
        if not args.surgical_dirs:
            ap.error("--scene surgical needs --surgical-dirs (phantoms with their preop/)")
        run_surgical(args.surgical_dirs, verbose=args.verbose)
        return 0
    if not args.skip_phantom:
        phantoms = args.phantom
        if not phantoms:
            from ralpmr.phantom import make_phantom

            phantoms = [Path(tempfile.mkdtemp(prefix="ralpmr-bench-")) / "phantom"]
            print(f"making phantom (seed 3) in {phantoms[0]} …")
            make_phantom(phantoms[0], seed=3)
        for phantom in phantoms:
            run_phantom(phantom, args.n, args.outliers, args.cpd_n, args.noise_seeds, only=args.methods)
        if args.similarity_n > 0:
            run_similarity(phantoms[0], args.similarity_n)
    if args.bump_seeds > 0:
        run_deformation(args.bump_seeds)
    if args.liver_n > 0:
        run_liver(args.liver_n)
    return 0


if __name__ == "__main__":
    sys.exit(main())
