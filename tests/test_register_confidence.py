"""Predicted registration error and confidence (``ralpmr.register.confidence``)."""

from __future__ import annotations

import numpy as np
import pytest

from ralpmr.register import register_surface, transform_errors
from ralpmr.register._cloud import ModelIndex
from ralpmr.register._probes import point_losses, refit_point_to_plane
from ralpmr.register.confidence import ConfidenceParams, chi2_3_cdf, predict_registration_error
from ralpmr.phantom.registration_problems import make_problem, perturb_transform
from ralpmr.transforms import apply_transform


@pytest.fixture(scope="module")
def problem():
    return make_problem(0, outlier_fraction=0.2)


def _register(P, keep=None, **kw):
    keep = np.ones(len(P["data_points"]), bool) if keep is None else keep
    return register_surface(
        P["model_points"],
        P["model_normals"],
        P["data_points"][keep],
        data_pixels=P["data_pixels"][keep],
        image_size=P["image_size"],
        K=P["K"],
        target_mri=P["tumour_mri"],
        **kw,
    )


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
    few = predict_registration_error(
        T, model, normals, front[::20] + rng.normal(0, 0.2, front[::20].shape), target, probe=False
    )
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
    out = predict_registration_error(
        T, 20.0 * u, u, front, np.array([0.0, 15.0, 0.0]), params=ConfidenceParams(probe_deg=(8.0,))
    )
    assert len(out["probes"]) == 4
    assert out["ambiguity_rotation_deg"] > 4.0 and out["ambiguity_tre_mm"] > 1.0


def _ellipsoid_front():
    rng = np.random.default_rng(3)
    u = rng.normal(size=(4000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    m = u * [20.0, 14.0, 17.0]
    n = u / [20.0, 14.0, 17.0]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    T = np.eye(4)
    T[:3, 3] = [0, 0, 80]
    return m, n, T, m[m[:, 2] < 0] + T[:3, 3]


def test_point_losses_are_lowest_at_the_true_pose():
    m, n, T, data = _ellipsoid_front()
    T_off = T.copy()
    T_off[:3, 3] += [1.5, 0, 0]
    losses = point_losses(np.stack([T, T_off]), ModelIndex(m, reach=3.0), m, n, data, 2.0)
    assert losses.shape == (2, len(data)) and np.all((losses >= 0) & (losses <= 1))
    assert losses[0].sum() < losses[1].sum()


def test_batched_restarts_each_return_to_the_minimum_as_one_restart_alone_does():
    m, n, T, data = _ellipsoid_front()
    tree = ModelIndex(m, reach=3.0)
    starts = []
    for k, shift in enumerate(([1.0, 0, 0], [0, -1.0, 0.5], [0, 0, 1.0], [100.0, 0, 0])):
        S = perturb_transform(T, T[:3, 3], 3.0 * (k % 3), 0.0, np.random.default_rng(k)) if k < 3 else T.copy()
        S[:3, 3] += shift
        starts.append(S)
    ends, settled, _ = refit_point_to_plane(np.stack(starts), tree, m, n, data, 2.0, iterations=30)
    for k in range(3):
        alone, alone_settled, _ = refit_point_to_plane(starts[k][None], tree, m, n, data, 2.0, iterations=30)
        assert settled[k] and alone_settled[0]
        assert np.allclose(ends[k], alone[0], atol=1e-9)
        rot, shift = transform_errors(ends[k], T, np.zeros(3))
        assert rot < 0.5 and shift < 0.5  # from 0–6° and ~1 mm off
    # 100 mm off, nothing pairs: the start does not move and has not settled
    assert not settled[3] and np.array_equal(ends[3], starts[3])


def test_restarts_are_scored_where_their_last_pairs_were_found():
    """Each end is the last pose paired, and its losses are point_losses' there (no query spent on them)."""
    m, n, T, data = _ellipsoid_front()
    tree = ModelIndex(m, reach=3.0)
    starts = [perturb_transform(T, T[:3, 3], 4.0, 1.0, np.random.default_rng(k)) for k in range(3)]
    starts.append(T.copy())
    starts[3][:3, 3] += [100.0, 0, 0]  # nothing pairs
    # after 3 iterations the restarts are still moving when they are scored; after 30 they have settled
    for iterations, moved in ((3, False), (30, True)):
        ends, settled, losses = refit_point_to_plane(np.stack(starts), tree, m, n, data, 2.0, iterations)
        assert np.allclose(losses, point_losses(ends, tree, m, n, data, 2.0), atol=1e-12)
        assert np.array_equal(ends[3], starts[3]) and np.all(losses[3] == 1.0)
        assert settled[:3].all() == moved and not settled[3]
    rot, shift = transform_errors(ends[0], T, np.zeros(3))
    assert rot < 0.5 and shift < 0.5


def test_chi2_3_cdf():
    assert chi2_3_cdf(0.0) == 0.0 and chi2_3_cdf(float("inf")) == 1.0
    assert chi2_3_cdf(6.2514) == pytest.approx(0.9, abs=1e-3)  # the 90 % quantile of χ²₃
    assert chi2_3_cdf(2.366) == pytest.approx(0.5, abs=1e-3)


def _bumped_window(P, amplitude_mm, window_mm=16.0, offset_mm=(8.0, 0.0), width_mm=7.0):
    """The gland seen through a window, its surface pulled toward the camera by a retraction bump."""
    front = apply_transform(P["T_true"], P["center_mri"])
    d = P["data_points"].copy()
    keep = np.hypot(d[:, 0] - front[0], d[:, 1] - front[1]) < window_mm
    b = front[:2] + np.asarray(offset_mm)
    g = np.exp(-((d[:, 0] - b[0]) ** 2 + (d[:, 1] - b[1]) ** 2) / (2.0 * width_mm**2))
    d[:, 2] -= amplitude_mm * g * ~P["is_outlier"]
    under = keep & (np.hypot(d[:, 0] - b[0], d[:, 1] - b[1]) < 2.0)
    contact = d[under][np.argmin(d[under][:, 2])][None, :]  # the tissue under the instrument tip
    return d, keep, contact


def test_a_deformed_gland_whose_rigid_fit_turns_is_not_ok_when_an_instrument_touches_it(problem):
    """A 3 mm retraction bump turns the rigid fit by > 5° with small residuals and no other
    minimum: without the deformation term it comes back ok (the wrong overlay that calls
    itself right); with the tissue under the instrument tip given, it must fail and say why."""
    P = problem
    d, keep, contact = _bumped_window(P, 3.0)
    args = dict(data_pixels=P["data_pixels"][keep], image_size=P["image_size"], K=P["K"], target_mri=P["tumour_mri"])
    blind = register_surface(P["model_points"], P["model_normals"], d[keep], **args)
    rot = transform_errors(blind.T_mri_to_camera, P["T_true"], P["tumour_mri"])[0]
    assert rot > 5.0 and blind.status == "ok"  # the failure this guards against
    r = register_surface(P["model_points"], P["model_normals"], d[keep], contact_points=contact, **args)
    assert r.status == "failed" and "gland deformed under an instrument" in r.reason
    assert r.predicted_rotation_deg > 6.0 > 0.0 < r.extras["confidence"]["deformation_rotation_deg"]
    np.testing.assert_allclose(r.T_mri_to_camera, blind.T_mri_to_camera)  # the pose itself is unchanged


def test_deformation_bias_is_zero_without_contacts_and_linear_in_the_bump(problem):
    from scipy.spatial import cKDTree

    from ralpmr.register.confidence import deformation_bias, tukey_system

    P = problem
    d, keep, contact = _bumped_window(P, 0.0)
    m, n = P["model_points"], P["model_normals"]
    system = tukey_system(P["T_true"], cKDTree(m), m, n, d[keep], 2.0)
    none = deformation_bias(system, P["T_true"], P["tumour_mri"], np.zeros((0, 3)))
    assert none["rotation_deg"] == 0.0 and none["n_centres"] == 0
    small = deformation_bias(system, P["T_true"], P["tumour_mri"], contact, ConfidenceParams(retraction_mm=1.0))
    large = deformation_bias(system, P["T_true"], P["tumour_mri"], contact, ConfidenceParams(retraction_mm=3.0))
    assert small["n_centres"] > 0 and small["rotation_deg"] > 0.5
    assert large["rotation_deg"] == pytest.approx(3.0 * small["rotation_deg"], rel=1e-6)
    assert large["target_mm"] == pytest.approx(3.0 * small["target_mm"], rel=1e-6)


def test_a_bump_kept_out_of_the_data_biases_the_fit_only_through_its_tails(problem):
    """With the tissue near the contact left out of the fit, the linearised bias of a bump there shrinks."""
    from scipy.spatial import cKDTree

    from ralpmr.register.confidence import deformation_bias, tukey_system

    P = problem
    d, keep, contact = _bumped_window(P, 0.0, window_mm=25.0)
    m, n = P["model_points"], P["model_normals"]
    tree = cKDTree(m)
    far = np.linalg.norm(d - contact, axis=1) > 15.0
    inside = deformation_bias(
        tukey_system(P["T_true"], tree, m, n, d[keep], 2.0), P["T_true"], P["tumour_mri"], contact
    )
    outside = deformation_bias(
        tukey_system(P["T_true"], tree, m, n, d[keep & far], 2.0), P["T_true"], P["tumour_mri"], contact
    )
    assert inside["n_centres"] == outside["n_centres"] == 7  # the contact and six points on its radius
    assert inside["rotation_deg"] > 1.0
    assert outside["rotation_deg"] < 0.5 * inside["rotation_deg"]
    assert outside["target_mm"] < inside["target_mm"]
