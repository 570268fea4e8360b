"""Fuzzy-correspondence registration on synthetic problems with known transforms."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ralpmr.register import RegistrationOptions, register_surface, transform_errors
from ralpmr.register.fuzzy import NeighbourGrid, surface_residuals, voxel_downsample
from ralpmr.register.prior import perturb_transform
from ralpmr.register.synthetic import make_problem
from ralpmr.transforms import apply_transform, make_transform

FAST = RegistrationOptions(start_angle_deg=0.0)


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


def test_truth_is_a_fixed_point_without_outliers():
    P = _problem(2, outlier_fraction=0.0, background=False)
    res = _register(P, P["T_true"])
    rot, t = transform_errors(res.T_mri_to_camera, P["T_true"], P["center_mri"])
    assert res.ok and rot < 2.0 and t < 0.6, (rot, t)


def test_multi_start_from_the_view_prior_alone(problem):
    """No T_init: the RALP prior + data centroid, then multi-start."""
    P = problem
    res = register_surface(P["model_points"], P["model_normals"], P["data_points"], data_pixels=P["data_pixels"],
                           image_size=P["image_size"], K=P["K"], options=RegistrationOptions(levels=((3.0, 4.0), (2.0, 2.5))))
    _, t = transform_errors(res.T_mri_to_camera, P["T_true"], P["center_mri"])
    assert res.ok and res.n_starts == 7 and t < 2.5, (t, res.reason)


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
    assert transform_errors(res.T_mri_to_camera, T_true, c)[1] < 2.0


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


def test_surface_residuals_are_point_to_plane():
    # A flat model: residuals are the heights above it.
    g = np.stack(np.meshgrid(np.linspace(-10, 10, 41), np.linspace(-10, 10, 41)), -1).reshape(-1, 2)
    model = np.column_stack([g, np.zeros(len(g))])
    normals = np.tile([0.0, 0.0, 1.0], (len(g), 1))
    data = np.array([[0.1, 0.2, 0.7], [3.3, -2.1, -1.5]])
    np.testing.assert_allclose(surface_residuals(np.eye(4), model, normals, data), [0.7, 1.5], atol=1e-9)


def test_voxel_downsample_averages_per_voxel():
    p = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [5.0, 5.0, 5.0]])
    out = voxel_downsample(p, 1.0)
    assert len(out) == 2
    np.testing.assert_allclose(sorted(out[:, 0]), [0.2, 5.0])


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
    from ralpmr.register import register_case_to_points
    from ralpmr.transforms import transform_from_list

    case, points = _write_case(tmp_path, problem)
    out = register_case_to_points(case, points, case / "calibration.json",
                                  options=RegistrationOptions(levels=((3.0, 4.0), (2.0, 2.5))))
    assert out["status"] == "ok", out["reason"]
    T = transform_from_list(out["T_mri_to_camera"])
    assert transform_errors(T, problem["T_true"], problem["center_mri"])[1] < 3.0

    out_json = tmp_path / "registration.json"
    rc = main(["register", str(case), "--points", str(points), "-o", str(out_json)])
    written = json.loads(out_json.read_text())
    assert rc == (0 if written["status"] == "ok" else 3)
    assert {"status", "reason", "T_mri_to_camera", "mean_residual_mm", "inlier_fraction", "coverage", "seconds"} <= set(written)

    # A reconstruction flagged as smeared (blood on the lens) → failed, exit code 3.
    (points.parent / "reconstruction.json").write_text(json.dumps({"warnings": ["image_smeared"]}))
    rc = main(["register", str(case), "--points", str(points), "-o", str(out_json)])
    assert rc == 3 and "image_smeared" in json.loads(out_json.read_text())["reason"]


def test_register_case_without_preop_points_is_one_clear_error(tmp_path, problem):
    from ralpmr.errors import RalpmrError
    from ralpmr.register import register_case_to_points

    case, points = _write_case(tmp_path, problem)
    (case / "preop" / "points" / "prostate.ply").unlink()
    with pytest.raises(RalpmrError, match="prostate.ply"):
        register_case_to_points(case, points, case / "calibration.json")


@pytest.mark.slow
def test_phantom_truth_depth_registration(phantom_dir):
    """The phantom's true depth map (1 mm noise, 20 % outliers) and true prostate surface."""
    from ralpmr.register.synthetic import phantom_problem

    P = phantom_problem(phantom_dir, 0, outlier_fraction=0.2, pixel_step=8)
    T0 = perturb_transform(P["T_true"], apply_transform(P["T_true"], P["center_mri"]), 10.0, 8.0, np.random.default_rng(5))
    res = _register(P, T0, RegistrationOptions())
    rot, t = transform_errors(res.T_mri_to_camera, P["T_true"], P["center_mri"])
    tre = transform_errors(res.T_mri_to_camera, P["T_true"], P["tumour_mri"])[1]
    assert res.ok, res.reason
    assert t < 2.0 and tre < 2.5, (rot, t, tre)
    assert res.mean_residual_mm < 1.2
