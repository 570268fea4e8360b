"""Fuzzy-correspondence registration on synthetic problems with known transforms."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ralpmr.register import ModelMemo, RegistrationOptions, register_surface, transform_errors
from ralpmr.register._cloud import NeighbourGrid, surface_residuals, voxel_downsample
from ralpmr.register.visible import warm_view
from ralpmr.register.options import AcceptanceOptions, ScheduleOptions
from ralpmr.phantom.registration_problems import make_problem, perturb_transform
from ralpmr.transforms import apply_transform, make_transform

FAST = RegistrationOptions()


def _problem(seed=0, **kw):
    kw.setdefault("pixel_step", 12)
    kw.setdefault("n_model", 3000)
    return make_problem(seed, **kw)


def _register(P, T0, options=None, **kw):
    return register_surface(P["model_points"], P["model_normals"], P["data_points"], T_init=T0,
                            data_pixels=P["data_pixels"], image_size=P["image_size"], K=P["K"],
                            options=options or FAST, **kw)


@pytest.fixture(scope="module")
def problem():
    return _problem(0, outlier_fraction=0.2)


def test_recovers_pose_from_a_perturbed_start_with_outliers(problem):
    P = problem
    T0 = perturb_transform(P["T_true"], apply_transform(P["T_true"], P["center_mri"]), 12.0, 6.0, np.random.default_rng(1))
    start_rot, start_t = transform_errors(T0, P["T_true"], P["center_mri"])
    res = _register(P, T0, RegistrationOptions())
    rot, t = transform_errors(res.T_mri_to_camera, P["T_true"], P["center_mri"])
    tre = transform_errors(res.T_mri_to_camera, P["T_true"], P["tumour_mri"])[1]
    assert res.status == "ok", res.reason
    assert t < 2.0 and tre < 2.0, (rot, t, tre)
    # A smooth partial view leaves the rotation looser than the position (docs/registration.md).
    assert rot < start_rot and t < 0.3 * start_t, (rot, start_rot, t, start_t)
    # 1 mm noise per axis → ~0.8 mm mean point-to-plane distance for the inliers.
    assert 0.5 < res.mean_residual_mm < 1.2
    assert res.coverage > 0.8
    assert res.n_data_used > 1000 and res.residuals_mm.shape == (res.n_data_used,)


@pytest.mark.parametrize("seed", [1, 2])
def test_strict_success_from_wide_starts_with_outliers(problem, seed):
    """The issue's criterion: < 2° and < 2 mm at the gland centre from up to 25° / 15 mm off."""
    P = problem
    rng = np.random.default_rng(seed)
    T0 = perturb_transform(P["T_true"], apply_transform(P["T_true"], P["center_mri"]), rng.uniform(15, 25),
                           rng.uniform(8, 15), rng)
    res = _register(P, T0, RegistrationOptions())
    rot, t = transform_errors(res.T_mri_to_camera, P["T_true"], P["center_mri"])
    assert res.ok, res.reason
    assert rot < 2.0 and t < 2.0, (rot, t, res.extras.get("refined_wide"))
    assert res.extras["refined_wide"]["accepted"]


def test_truth_is_a_fixed_point_without_outliers():
    P = _problem(2, outlier_fraction=0.0, background=False)
    res = _register(P, P["T_true"])
    rot, t = transform_errors(res.T_mri_to_camera, P["T_true"], P["center_mri"])
    assert res.ok and rot < 2.0 and t < 0.6, (rot, t)


def test_from_the_view_prior_alone(problem):
    """No T_init: one start, the RALP prior + data centroid."""
    P = problem
    res = register_surface(P["model_points"], P["model_normals"], P["data_points"], data_pixels=P["data_pixels"],
                           image_size=P["image_size"], K=P["K"],
                           options=RegistrationOptions(schedule=ScheduleOptions(levels=((3.0, 4.0), (2.0, 2.5)))))
    _, t = transform_errors(res.T_mri_to_camera, P["T_true"], P["center_mri"])
    assert res.ok and res.n_starts == 1 and t < 2.5, (t, res.reason)


def test_similarity_recovers_scale():
    P = _problem(3, outlier_fraction=0.1)
    c = P["center_mri"]
    s = 1.08
    model = (P["model_points"] - c) / s + c  # the model is too small by 1/s; the truth scales it back
    T_true = P["T_true"] @ make_transform(np.eye(3) * s, c - s * c)
    T0 = perturb_transform(T_true, apply_transform(T_true, c), 5.0, 3.0, np.random.default_rng(3))
    res = register_surface(model, P["model_normals"], P["data_points"], T_init=T0, similarity=True,
                           data_pixels=P["data_pixels"], image_size=P["image_size"], K=P["K"], options=FAST)
    assert res.ok, res.reason
    assert abs(res.scale - s) < 0.03, res.scale
    rot, t = transform_errors(res.T_mri_to_camera, T_true, c)
    # The polish refines rotation and translation at the fitted scale.
    assert res.extras["refined_wide"]["accepted"] and rot < 2.0 and t < 2.0, (rot, t)


def test_too_few_points_is_failed_not_an_exception(problem):
    P = problem
    res = register_surface(P["model_points"], P["model_normals"], P["data_points"][:50])
    assert res.status == "failed" and "too few data points" in res.reason and res.n_data_used == 50


def test_metres_versus_millimetres_is_reported(problem):
    P = problem
    data_m = apply_transform(P["T_true"], P["model_points"]) / 1000.0
    res = register_surface(P["model_points"], P["model_normals"], data_m)
    assert res.status == "failed" and "scales differ" in res.reason and "metres" in res.reason


def test_nans_are_dropped_and_counted(problem):
    P = problem
    d = P["data_points"].copy()
    d[::10, 1] = np.nan
    T0 = P["T_true"]
    res = register_surface(P["model_points"], P["model_normals"], d, T_init=T0, options=FAST)
    assert res.n_dropped_nan == len(d[::10])
    assert res.n_data_used == len(d) - res.n_dropped_nan


def test_flagged_reconstruction_fails_but_keeps_the_pose(problem):
    P = problem
    res = _register(P, P["T_true"], reconstruction_flags=["image_smeared"])
    assert res.status == "failed" and "image_smeared" in res.reason
    assert transform_errors(res.T_mri_to_camera, P["T_true"], P["center_mri"])[1] < 2.0


def test_wrong_surface_is_failed():
    """Data from a flat plate: nothing like a gland → implausible coverage/residual."""
    P = _problem(4, outlier_fraction=0.0)
    rng = np.random.default_rng(0)
    plate = np.column_stack([rng.uniform(-30, 30, 5000), rng.uniform(-30, 30, 5000), 75 + rng.normal(0, 1.0, 5000)])
    res = register_surface(P["model_points"], P["model_normals"], plate, options=FAST)
    assert res.status == "failed"
    assert any(gate in res.reason for gate in ("coverage", "residual", "inlier fraction")), res.reason


def test_inward_normals_are_flipped(problem):
    P = problem
    res = register_surface(P["model_points"], -P["model_normals"], P["data_points"], T_init=P["T_true"],
                           data_pixels=P["data_pixels"], image_size=P["image_size"], K=P["K"], options=FAST)
    assert res.ok and transform_errors(res.T_mri_to_camera, P["T_true"], P["center_mri"])[1] < 2.0


def test_to_dict_is_json_with_the_contract_keys(problem):
    P = problem
    res = _register(P, P["T_true"])
    d = res.to_dict()
    for key in ("status", "reason", "T_mri_to_camera", "mean_residual_mm", "median_residual_mm", "p95_residual_mm",
                "inlier_fraction", "coverage", "seconds", "n_data_used", "n_dropped_nan"):
        assert key in d
    assert "residuals_mm" not in d
    json.dumps(d)
    assert len(res.to_dict(include_residuals=True)["residuals_mm"]) == res.n_data_used


def test_model_memo_builds_once_per_inputs():
    memo, calls = ModelMemo(), []
    a = np.arange(12.0).reshape(4, 3)

    def build():
        calls.append(1)
        return len(calls)

    assert memo.get(("k",), (a, None), build) == 1
    assert memo.get(("k",), (a.copy(), None), build) == 1  # equal arrays: kept
    assert memo.get(("k",), (a + 1.0, None), build) == 2  # other models: built again
    assert memo.get(("k",), (a + 1.0, a), build) == 3
    assert memo.get(("other",), (a + 1.0, a), build) == 4
    copied = pickle.loads(pickle.dumps(memo))  # a pre-op record copied or sent elsewhere starts empty
    assert copied.get(("k",), (a + 1.0, a), build) == 5


class _CountingMemo(ModelMemo):
    def __init__(self):
        super().__init__()
        self.builds = []

    def get(self, key, inputs, build):
        return super().get(key, inputs, lambda: (self.builds.append(key[0]), build())[1])


def test_model_memo_gives_the_registration_without_it(problem):
    """The pre-op-only work kept across calls changes no bit of the result, and follows other models."""
    P = problem
    m, n = P["model_points"], P["model_normals"]
    # context above the cap on context points, so its random subsample is drawn and replayed
    ctx = np.concatenate([m + off for off in ([40.0, 0, 0], [0, 40.0, 0], [0, 0, 40.0])])
    ctx_n = np.tile(n, (3, 1))
    memo = _CountingMemo()
    warm_view(memo, m, n, ctx, ctx_n, FAST)  # what the capture does beside the reconstruction
    assert memo.builds == ["context", "structures", "image_share"]
    for c, cn, runs in ((ctx, ctx_n, 2), (ctx[::2] + 1.0, ctx_n[::2], 1)):
        plain = _register(P, P["T_true"], context_points=c, context_normals=cn)
        for _ in range(runs):
            res = _register(P, P["T_true"], context_points=c, context_normals=cn, memo=memo)
            assert np.array_equal(res.T_mri_to_camera, plain.T_mri_to_camera)
            assert (res.status, res.predicted_tre_mm, res.confidence) == (
                plain.status, plain.predicted_tre_mm, plain.confidence)
        if runs == 2:
            assert memo.builds == ["context", "structures", "image_share"]  # the warmed entries served both
    assert memo.builds == ["context", "structures", "image_share", "context", "structures"]  # other context


def test_surface_residuals_are_point_to_plane():
    # A flat model: residuals are the heights above it.
    g = np.stack(np.meshgrid(np.linspace(-10, 10, 41), np.linspace(-10, 10, 41)), -1).reshape(-1, 2)
    model = np.column_stack([g, np.zeros(len(g))])
    normals = np.tile([0.0, 0.0, 1.0], (len(g), 1))
    data = np.array([[0.1, 0.2, 0.7], [3.3, -2.1, -1.5]])
    np.testing.assert_allclose(surface_residuals(np.eye(4), model, normals, data), [0.7, 1.5], atol=1e-9)


def test_bounded_surface_residuals_are_exact_below_the_bound_and_inf_above():
    rng = np.random.default_rng(4)
    u = rng.normal(size=(3000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    model, normals = 15.0 * u, u
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    T[:3, 3] = [5.0, -3.0, 90.0]
    data = apply_transform(T, 15.0 * u[:400] * rng.uniform(0.6, 1.5, (400, 1)) + rng.normal(0, 2.0, (400, 3)))
    exact = surface_residuals(T, model, normals, data)
    bounded = surface_residuals(T, model, normals, data, below_mm=3.0)
    below = exact < 3.0
    assert 50 < below.sum() < 350  # both kinds of point are tested
    np.testing.assert_array_equal(bounded[below], exact[below])
    assert np.all(bounded[~below] >= 3.0) and np.isinf(bounded[~below]).any()


def test_voxel_downsample_averages_per_voxel():
    p = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [5.0, 5.0, 5.0]])
    out = voxel_downsample(p, 1.0)
    assert len(out) == 2
    np.testing.assert_allclose(sorted(out[:, 0]), [0.2, 5.0])


def test_voxel_downsample_counts_and_normals():
    p = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [5.0, 5.0, 5.0]])
    nrm = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    out, n_out, counts = voxel_downsample(p, 1.0, nrm, return_counts=True)
    order = np.argsort(out[:, 0])
    np.testing.assert_allclose(counts[order], [2, 1])
    np.testing.assert_allclose(n_out[order][0], [0.0, np.sqrt(0.5), np.sqrt(0.5)])
    pts, counts = voxel_downsample(p, 0.0, return_counts=True)
    assert len(pts) == 3 and np.all(counts == 1)


def test_refine_on_weighted_voxel_means_matches_all_points():
    """Count-weighted voxel means carry the information of every point: same pose, a fraction of the cost."""
    from ralpmr.register._polish import refine_point_to_plane

    P = _problem(5, outlier_fraction=0.0, pixel_step=4)
    T0 = perturb_transform(P["T_true"], apply_transform(P["T_true"], P["center_mri"]), 4.0, 2.0, np.random.default_rng(2))
    T_all = refine_point_to_plane(T0, P["model_points"], P["model_normals"], P["data_points"], (4.0, 2.0), 20)
    means, counts = voxel_downsample(P["data_points"], 2.0, return_counts=True)
    assert len(means) < len(P["data_points"]) / 2
    info: dict = {}
    T_vox = refine_point_to_plane(T0, P["model_points"], P["model_normals"], means, (4.0, 2.0), 20,
                                  data_weights=counts, info=info)
    assert max(transform_errors(T_vox, T_all, P["center_mri"])) < 0.5
    assert max(transform_errors(T_vox, P["T_true"], P["center_mri"])) < 1.5
    assert info["thresholds_mm"][:2] == [4.0, 2.0] and len(info["iterations"]) == len(info["thresholds_mm"])


def test_refine_adds_a_tighter_stage_for_low_noise_data():
    from ralpmr.register._polish import refine_point_to_plane

    P = _problem(6, noise_mm=0.2, outlier_fraction=0.0, background=False)
    info: dict = {}
    T = refine_point_to_plane(P["T_true"], P["model_points"], P["model_normals"], P["data_points"], (4.0, 2.0), 10,
                              adaptive_min_mm=1.0, info=info)
    assert len(info["thresholds_mm"]) == 3 and info["thresholds_mm"][-1] == pytest.approx(1.0)
    assert max(transform_errors(T, P["T_true"], P["center_mri"])) < 0.5


def test_open_patch_with_normals_facing_away_is_oriented_to_the_camera():
    """An open surface (a CT cut to the visible region): the camera-facing side is its outside."""
    g = np.stack(np.meshgrid(np.linspace(-20, 20, 60), np.linspace(-20, 20, 60)), -1).reshape(-1, 2)
    bump = 6.0 * np.exp(-(g[:, 0] ** 2 + g[:, 1] ** 2) / 150.0) + 2.0 * np.sin(g[:, 0] / 6.0)
    patch = np.column_stack([g, 60.0 - bump])  # already in the camera frame, bulging towards it
    from ralpmr.register._cloud import estimate_normals

    normals = estimate_normals(patch)
    normals[normals[:, 2] < 0] *= -1  # all facing away from the camera: the wrong side
    rng = np.random.default_rng(0)
    data = patch + rng.normal(0.0, 0.2, patch.shape)
    T0 = perturb_transform(np.eye(4), patch.mean(axis=0), 4.0, 2.0, rng)
    opts = RegistrationOptions(central_fraction=1.0, acceptance=AcceptanceOptions(max_prior_deviation_deg=180.0))
    res = register_surface(patch, normals, data, T_init=T0, options=opts)
    assert res.extras["refined_wide"]["accepted"], res.extras["refined_wide"]
    assert max(transform_errors(res.T_mri_to_camera, np.eye(4), patch.mean(axis=0))) < 1.0


def test_neighbour_grid_matches_exact_neighbours():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 20, (3000, 3))
    q = rng.uniform(2, 18, (500, 3))
    grid = NeighbourGrid(pts, 1.0, 6, 3.0)
    dist, _ = grid.query(q)
    from scipy.spatial import cKDTree

    exact, _ = cKDTree(pts).query(q, k=1)
    # The grid's best candidate is within a cell diagonal of the true nearest neighbour.
    assert np.all(dist.min(axis=1) <= exact + np.sqrt(3) * 1.0 + 1e-9)
    assert np.median(dist.min(axis=1) - exact) < 0.05
    far, _ = grid.query(np.array([[100.0, 100.0, 100.0]]))
    assert np.isinf(far).all()


def test_neighbour_grid_is_empty_away_from_a_surface():
    """Only a shell around the points has table rows; inside the bounding box but far away → inf."""
    g = np.stack(np.meshgrid(np.linspace(0, 30, 61), np.linspace(0, 30, 61)), -1).reshape(-1, 2)
    sheet = np.column_stack([g, np.zeros(len(g))])
    sheet = np.concatenate([sheet, sheet + [0.0, 0.0, 30.0]])  # two parallel sheets 30 mm apart
    grid = NeighbourGrid(sheet, 1.0, 4, 3.0)
    assert grid.active.mean() < 0.5
    near, _ = grid.query(np.array([[15.0, 15.0, 2.0]]))
    mid, _ = grid.query(np.array([[15.0, 15.0, 15.0]]))
    assert np.isfinite(near).all() and near.min() == pytest.approx(2.0, abs=0.5 * np.sqrt(3))
    assert np.isinf(mid).all()


def _write_case(tmp_path, P, with_context=False):
    from ralpmr.io.calibration import CameraIntrinsics, StereoCalibration, save_calibration
    from ralpmr.io.ply import write_ply

    case = tmp_path / "case"
    (case / "preop" / "points").mkdir(parents=True)
    (case / "preop" / "preop.json").write_text("{}")
    write_ply(case / "preop" / "points" / "prostate.ply", P["model_points"], normals=P["model_normals"])
    K = P["K"]
    calib = StereoCalibration(P["image_size"], CameraIntrinsics(K, np.zeros(5)), CameraIntrinsics(K, np.zeros(5)),
                              np.eye(3), [-5.0, 0.0, 0.0])
    save_calibration(case / "calibration.json", calib)
    rec = tmp_path / "rec"
    rec.mkdir()
    write_ply(rec / "points.ply", P["data_points"])
    return case, rec / "points.ply"


def test_register_case_to_points_and_cli(tmp_path, problem):
    from ralpmr.cli.main import main
    from ralpmr.pipeline.register_case import register_case_to_points
    from ralpmr.transforms import transform_from_list

    case, points = _write_case(tmp_path, problem)
    levels = ScheduleOptions(levels=((3.0, 4.0), (2.0, 2.5)))
    out = register_case_to_points(case, points, case / "calibration.json",
                                  options=RegistrationOptions(schedule=levels))
    assert out["status"] == "ok", out["reason"]
    T = transform_from_list(out["T_mri_to_camera"])
    assert transform_errors(T, problem["T_true"], problem["center_mri"])[1] < 3.0

    out_json = tmp_path / "registration.json"
    rc = main(["register", str(case), "--points", str(points), "-o", str(out_json)])
    written = json.loads(out_json.read_text())
    assert rc == (0 if written["status"] == "ok" else 3)
    assert {"status", "reason", "T_mri_to_camera", "mean_residual_mm", "inlier_fraction", "coverage", "seconds"} <= set(written)

    # --nonrigid: the rigid pose is kept; the deformed surface is written beside the JSON.
    rc = main(["register", str(case), "--points", str(points), "--nonrigid", "-o", str(out_json), "--force"])
    written_nr = json.loads(out_json.read_text())
    assert written_nr["T_mri_to_camera"] == written["T_mri_to_camera"]
    surface = tmp_path / "registration_prostate_nonrigid.ply"
    assert written_nr["nonrigid"]["surface"] == str(surface) and surface.is_file()
    from ralpmr.io.ply import read_ply

    assert len(read_ply(surface)["vertices"]) > 100

    # A reconstruction flagged as smeared (blood on the lens) → failed, exit code 3.
    (points.parent / "reconstruction.json").write_text(json.dumps({"warnings": ["image_smeared"]}))
    rc = main(["register", str(case), "--points", str(points), "-o", str(out_json), "--force"])
    assert rc == 3 and "image_smeared" in json.loads(out_json.read_text())["reason"]


def test_the_central_fraction_option_chooses_the_points_fitted(tmp_path, problem):
    # reported as dead code: it reaches the fit (register/_prepare.py) and sets how many points it uses
    from ralpmr.cli.main import main

    case, points = _write_case(tmp_path, problem)
    used = {}
    for fraction in ("0.2", "1"):
        out = tmp_path / f"registration_{fraction}.json"
        main(["register", str(case), "--points", str(points), "--central-fraction", fraction, "-o", str(out), "-q"])
        used[fraction] = json.loads(out.read_text())["n_data_used"]
    assert used["1"] == len(problem["data_points"]) > used["0.2"] > 0


def test_register_case_without_preop_points_is_one_clear_error(tmp_path, problem):
    from ralpmr.errors import RalpmrError
    from ralpmr.pipeline.register_case import register_case_to_points

    case, points = _write_case(tmp_path, problem)
    (case / "preop" / "points" / "prostate.ply").unlink()
    with pytest.raises(RalpmrError, match="prostate.ply"):
        register_case_to_points(case, points, case / "calibration.json")


@pytest.mark.slow
def test_phantom_truth_depth_registration(phantom_dir):
    """The phantom's true depth map (1 mm noise, 20 % outliers) and true prostate surface."""
    from ralpmr.phantom.registration_problems import phantom_problem

    P = phantom_problem(phantom_dir, 0, outlier_fraction=0.2, pixel_step=8,
                        context_organs=("bladder", "seminal_vesicles", "urethra", "nvb_left", "nvb_right"))
    T0 = perturb_transform(P["T_true"], apply_transform(P["T_true"], P["center_mri"]), 20.0, 12.0, np.random.default_rng(5))
    res = _register(P, T0, RegistrationOptions())
    rot, t = transform_errors(res.T_mri_to_camera, P["T_true"], P["center_mri"])
    tre = transform_errors(res.T_mri_to_camera, P["T_true"], P["tumour_mri"])[1]
    assert res.ok, res.reason
    assert rot < 2.0 and t < 2.0 and tre < 1.5, (rot, t, tre)
    assert res.mean_residual_mm < 1.2

    # The context structures refine the prostate's pose locally (and report it).
    ctx = _register(P, T0, RegistrationOptions(), context_points=P["context_points"],
                    context_normals=P["context_normals"])
    assert ctx.ok and "refined_context" in ctx.extras
    rot_c, t_c = transform_errors(ctx.T_mri_to_camera, P["T_true"], P["center_mri"])
    assert rot_c < 2.0 and t_c < 2.0, (rot_c, t_c, ctx.extras["refined_context"])


def test_loose_level_tolerances_take_fewer_evaluations_and_keep_the_polished_pose(problem):
    """The fuzzy levels stop early (coarse 0.3, finest 0.2 deg/mm): the polish, not the levels, pins the pose."""
    P = problem
    centre = apply_transform(P["T_true"], P["center_mri"])
    T0 = perturb_transform(P["T_true"], centre, 10.0, 5.0, np.random.default_rng(3))
    tight = ScheduleOptions(step_tolerance=0.02, coarse_step_tolerance=0.02)
    runs = [_register(P, T0, RegistrationOptions(schedule=s)) for s in (tight, ScheduleOptions())]
    iterations = [sum(sum(level["iterations"]) for level in r.extras["levels"]) for r in runs]
    assert iterations[1] < iterations[0], iterations
    rot, t = transform_errors(runs[1].T_mri_to_camera, runs[0].T_mri_to_camera, P["center_mri"])
    assert rot < 0.1 and t < 0.1, (rot, t)
    assert runs[1].status == runs[0].status == "ok"


def test_hops_only_confidence_keeps_the_pose_and_predicts_nothing(problem, monkeypatch):
    """A first fit whose pose only starts another: its restarts may hop, but no prediction is reported or gates it."""
    from dataclasses import replace

    import ralpmr.register._gate as gate_module
    from ralpmr.register.options import ConfidenceOptions

    P = problem
    centre = apply_transform(P["T_true"], P["center_mri"])
    T0 = perturb_transform(P["T_true"], centre, 8.0, 4.0, np.random.default_rng(5))
    strict = ConfidenceOptions(max_predicted_tre_mm=1e-3)
    full = _register(P, T0, replace(FAST, confidence=strict))
    assert full.status == "failed" and "predicted tumour error" in full.reason
    hops_only = _register(P, T0, replace(FAST, confidence=replace(strict, hops_only=True)))
    np.testing.assert_array_equal(hops_only.T_mri_to_camera, full.T_mri_to_camera)
    assert hops_only.ok, hops_only.reason
    assert hops_only.predicted_tre_mm is None
    assert hops_only.extras["confidence"] == {"basin_hops": full.extras["confidence"]["basin_hops"]}

    calls = []
    real = gate_module.predict_registration_error
    monkeypatch.setattr(gate_module, "predict_registration_error", lambda *a, **k: calls.append(1) or real(*a, **k))
    _register(P, T0, replace(FAST, confidence=replace(strict, hops_only=True, basin_hops=0)))
    assert calls == []  # no hop allowed: nothing could move the pose


def test_inlier_gate_counts_the_tissue_the_fitted_context_explains():
    """Most of the data is tissue bed: against the prostate alone few points are inliers; given the bed as a context
    structure, the gate counts the tissue it explains, and only the gate's figure changes."""
    P = _problem(2, outlier_fraction=0.0)
    bed = ~P["on_gland"] & ~P["is_outlier"]
    assert bed.mean() > 0.3
    bed_mri = apply_transform(np.linalg.inv(P["T_true"]), P["data_points"][bed])
    alone = _register(P, P["T_true"])
    assert "inlier_fraction_with_context" not in alone.extras
    with_bed = _register(P, P["T_true"], context_points=bed_mri)
    counted = with_bed.extras["inlier_fraction_with_context"]
    assert counted > with_bed.inlier_fraction + 0.2, (counted, with_bed.inlier_fraction)
    assert abs(with_bed.inlier_fraction - alone.inlier_fraction) < 0.05  # the reported figure: the prostate's
    # a limit between the two figures fails the prostate alone and passes the prostate + the fitted bed
    limit = 0.5 * (counted + with_bed.inlier_fraction)
    strict = RegistrationOptions(schedule=FAST.schedule, acceptance=AcceptanceOptions(min_inlier_fraction=limit))
    assert "inlier fraction" in _register(P, P["T_true"], strict).reason
    assert "inlier fraction" not in _register(P, P["T_true"], strict, context_points=bed_mri).reason


@pytest.mark.slow
def test_a_basin_hop_goes_only_to_a_restart_that_settled(phantom_dir):
    """40 % uniform outliers: restarts 7-10° about the loosest axes end, still sliding, at a 5 % lower
    cost.  Hopping to one took this problem from 1.2° to 8.4° off, reported ok (the benchmark's 40 %
    row: 16/30 right, 12 wrong but ok); a restart still on a slope is not another minimum."""
    from ralpmr.phantom.registration_problems import phantom_problem

    P = phantom_problem(phantom_dir, 1, outlier_fraction=0.4)
    rng = np.random.default_rng(1040)  # the benchmark's starts at 40 %: its second one
    pivot = apply_transform(P["T_true"], P["center_mri"])
    T0 = [perturb_transform(P["T_true"], pivot, rng.uniform(0, 25), rng.uniform(0, 15), rng) for _ in range(2)][1]
    res = _register(P, T0, RegistrationOptions())
    rot, t = transform_errors(res.T_mri_to_camera, P["T_true"], P["center_mri"])
    assert res.ok and rot < 2.0 and t < 2.0, (res.status, rot, t, res.extras["confidence"]["basin_hops"])
    assert all(q["cost_ratio"] > 0.95 or not q["settled"] for q in res.extras["confidence"]["probes"])


@pytest.mark.slow
def test_a_polish_rejected_for_its_size_is_another_minimum_and_makes_the_fit_ambiguous(phantom_dir):
    """40 % outliers with the context: the fuzzy levels end 27.6° off; the polish and the context stage
    go most of the way back at a 1 % different fuzzy cost, and both are rejected for the size of the move.
    The pose kept was reported ok (predicted 1.1 mm, tumour 4.2 mm off): two poses 21° apart fit about
    equally well, which is an ambiguous fit."""
    from ralpmr.phantom.registration_problems import phantom_problem

    context = ("bladder", "seminal_vesicles", "urethra", "nvb_left", "nvb_right")
    P = phantom_problem(phantom_dir, 0, outlier_fraction=0.4, context_organs=context)
    rng = np.random.default_rng(1040)  # the benchmark's starts at 40 %: its ninth one
    pivot = apply_transform(P["T_true"], P["center_mri"])
    T0 = [perturb_transform(P["T_true"], pivot, rng.uniform(0, 25), rng.uniform(0, 15), rng) for _ in range(9)][8]
    res = _register(P, T0, RegistrationOptions(), context_points=P["context_points"],
                    context_normals=P["context_normals"])
    rot, _ = transform_errors(res.T_mri_to_camera, P["T_true"], P["center_mri"])
    assert not res.extras["refined_context"]["accepted"]
    assert rot < 3.0 or not res.ok, (rot, res.status, res.predicted_tre_mm)
    alternative = res.extras["confidence"]["alternatives"][0]
    assert alternative["cost_ratio"] <= 1.1 and alternative["rotation_deg"] > 5.0
    assert res.extras["confidence"]["ambiguity_rotation_deg"] >= alternative["rotation_deg"] - 1e-3
