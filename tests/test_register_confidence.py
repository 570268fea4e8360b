"""Predicted registration error and confidence (``ralpmr.register.confidence``)."""

from __future__ import annotations

import numpy as np
import pytest

from ralpmr.register import register_surface, transform_errors
from ralpmr.register.confidence import (
    ConfidenceParams,
    chi2_3_cdf,
    predict_registration_error,
    robust_cost,
)
from ralpmr.register.synthetic import make_problem
from ralpmr.transforms import apply_transform


@pytest.fixture(scope="module")
def problem():
    return make_problem(0, outlier_fraction=0.2)


def _register(P, keep=None, **kw):
    keep = np.ones(len(P["data_points"]), bool) if keep is None else keep
    return register_surface(P["model_points"], P["model_normals"], P["data_points"][keep],
                            data_pixels=P["data_pixels"][keep], image_size=P["image_size"], K=P["K"],
                            target_mri=P["tumour_mri"], **kw)


def test_a_well_seen_gland_is_ok_and_its_predicted_error_bounds_the_true_one(problem):
    r = _register(problem)
    tre = transform_errors(r.T_mri_to_camera, problem["T_true"], problem["tumour_mri"])[1]
    assert r.status == "ok", r.reason
    assert 0.0 <= r.confidence <= 1.0 and r.confidence > 0.5
    assert tre <= r.predicted_tre_mm < 3.0
    d = r.to_dict()
    assert {"confidence", "predicted_tre_mm", "predicted_rotation_deg"} <= set(d)
    assert {"covariance_tre_mm", "ambiguity_tre_mm", "probes"} <= set(d["diagnostics"]["confidence"])


def test_a_small_window_onto_the_gland_is_flagged(problem):
    """Seen through a 9 mm window the pose is loose: the prediction says so and the result fails."""
    P = problem
    front = apply_transform(P["T_true"], P["center_mri"])
    d = P["data_points"]
    keep = np.hypot(d[:, 0] - front[0], d[:, 1] - front[1]) < 9.0
    r = _register(P, keep)
    full = _register(P)
    assert r.status == "failed" and "predicted tumour error" in r.reason
    assert r.predicted_tre_mm > 3.0 > full.predicted_tre_mm
    assert r.confidence < full.confidence


def test_prediction_grows_with_noise_and_shrinks_with_data():
    rng = np.random.default_rng(1)
    # a patch of a sphere of radius 20 mm seen from the front, model = the sphere
    u = rng.normal(size=(6000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    model, normals = 20.0 * u, u
    front = u[u[:, 2] < -0.3] * 20.0 + [0, 0, 80]  # camera-facing cap, camera frame = LPS + offset
    T = np.eye(4)
    T[:3, 3] = [0, 0, 80]
    target = np.array([0.0, 0.0, 10.0])
    quiet = predict_registration_error(T, model, normals, front + rng.normal(0, 0.2, front.shape), target, probe=False)
    noisy = predict_registration_error(T, model, normals, front + rng.normal(0, 1.5, front.shape), target, probe=False)
    few = predict_registration_error(T, model, normals, front[::20] + rng.normal(0, 0.2, front[::20].shape), target,
                                     probe=False)
    assert quiet["covariance_tre_mm"] < noisy["covariance_tre_mm"]
    assert quiet["covariance_tre_mm"] < few["covariance_tre_mm"]
    # a sphere turns freely about its centre: the rotation is unconstrained
    assert quiet["covariance_rotation_deg"] > 20.0


def test_probes_find_distinct_minima_on_a_sphere():
    """On a sphere every rotation about the centre fits: the probes' poses count as alternatives."""
    rng = np.random.default_rng(2)
    u = rng.normal(size=(6000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    T = np.eye(4)
    T[:3, 3] = [0, 0, 80]
    front = u[u[:, 2] < -0.3] * 20.0 + [0, 0, 80]
    out = predict_registration_error(T, 20.0 * u, u, front, np.array([0.0, 15.0, 0.0]),
                                     params=ConfidenceParams(probe_deg=8.0))
    assert len(out["probes"]) == 4
    assert out["ambiguity_rotation_deg"] > 4.0 and out["ambiguity_tre_mm"] > 1.0


def test_robust_cost_is_lowest_at_the_true_pose():
    rng = np.random.default_rng(3)
    u = rng.normal(size=(4000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    m = u * [20.0, 14.0, 17.0]
    n = u / [20.0, 14.0, 17.0]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    from scipy.spatial import cKDTree

    T = np.eye(4)
    T[:3, 3] = [0, 0, 80]
    data = m[m[:, 2] < 0] + T[:3, 3]
    T_off = T.copy()
    T_off[:3, 3] += [1.5, 0, 0]
    tree = cKDTree(m)
    assert robust_cost(T, tree, m, n, data, 2.0) < robust_cost(T_off, tree, m, n, data, 2.0)


def test_chi2_3_cdf():
    assert chi2_3_cdf(0.0) == 0.0 and chi2_3_cdf(float("inf")) == 1.0
    assert chi2_3_cdf(6.2514) == pytest.approx(0.9, abs=1e-3)  # the 90 % quantile of χ²₃
    assert chi2_3_cdf(2.366) == pytest.approx(0.5, abs=1e-3)
