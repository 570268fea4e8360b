"""Scene-prior initialisation and central-region selection."""

from __future__ import annotations

import numpy as np
import pytest

from ralpmr.register.prior import (
    camera_facing,
    central_region_mask,
    initial_transform,
    project_points,
    select_central_region,
    transform_errors,
)
from ralpmr.phantom.registration_problems import make_problem, perturb_transform
from ralpmr.transforms import R_LPS_TO_CAMERA_PRIOR, apply_transform, make_transform


def test_view_prior_puts_apex_up_bladder_down_and_looks_posteriorly():
    R = R_LPS_TO_CAMERA_PRIOR
    # Posterior (+P) is into the image (+z), superior (bladder) is image-down (+y), right (−L) is +x.
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1])
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 1, 0])
    np.testing.assert_allclose(R @ [-1, 0, 0], [1, 0, 0])
    assert np.isclose(np.linalg.det(R), 1.0)


def test_central_region_is_forty_percent_of_the_area():
    w, h = 1280, 1024
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    mask = central_region_mask(np.column_stack([u.ravel(), v.ravel()]), (w, h), 0.4)
    assert abs(mask.mean() - 0.4) < 0.005
    assert mask.reshape(h, w)[h // 2, w // 2] and not mask.reshape(h, w)[0, 0]
    assert central_region_mask(np.array([[0.0, 0.0]]), (w, h), 1.0).all()
    with pytest.raises(ValueError):
        central_region_mask(np.zeros((1, 2)), (w, h), 0.0)


def test_select_central_region_projects_with_K_when_no_pixels():
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 512], [0, 0, 1]])
    pts = np.array([[0.0, 0.0, 80.0], [60.0, 0.0, 80.0], [0.0, -50.0, 80.0], [np.nan, 0, 80]])
    np.testing.assert_allclose(project_points(pts[:1], K), [[640, 512]])
    np.testing.assert_array_equal(select_central_region(pts, K=K, image_size=(1280, 1024)), [True, False, False, False])
    assert select_central_region(pts).all()  # neither pixels nor K: keep everything
    np.testing.assert_array_equal(select_central_region(pts, K=K), [True, False, False, False])  # size from K


def test_camera_facing():
    pts = np.array([[0.0, 0.0, 50.0], [0.0, 0.0, 50.0]])
    nrm = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(camera_facing(pts, nrm), [True, False])


def test_initial_transform_places_the_front_on_the_data():
    P = make_problem(1, outlier_fraction=0.2, pixel_step=12, n_model=3000)
    d = P["data_points"][select_central_region(P["data_points"], pixels=P["data_pixels"], image_size=P["image_size"])]
    R_true = P["T_true"][:3, :3]
    T = initial_transform(P["model_points"], P["model_normals"], d, R_true)
    assert np.allclose(T[:3, :3], R_true)
    # With the right rotation the data-derived translation is within a few mm.
    assert transform_errors(T, P["T_true"], P["center_mri"])[1] < 6.0
    T_prior = initial_transform(P["model_points"], P["model_normals"], d)
    assert np.allclose(T_prior[:3, :3], R_LPS_TO_CAMERA_PRIOR)


def test_perturb_transform_and_errors():
    rng = np.random.default_rng(0)
    T = make_transform(R_LPS_TO_CAMERA_PRIOR, [0.0, 0.0, 70.0])
    c = np.array([3.0, -2.0, 1.0])
    Tp = perturb_transform(T, apply_transform(T, c), 20.0, 7.0, rng)
    rot, t = transform_errors(Tp, T, c)
    assert abs(rot - 20.0) < 1e-6 and abs(t - 7.0) < 1e-6
