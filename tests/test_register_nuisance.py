"""Retraction fields fitted with the pose (``ralpmr.register.nuisance``)."""

from __future__ import annotations

import numpy as np
import pytest

from ralpmr.register import register_surface, transform_errors
from ralpmr.register._cloud import ModelIndex
from ralpmr.register.confidence import ConfidenceParams, _pairs, predict_registration_error
from ralpmr.register.nuisance import contact_centres, fit_pose_with_retractions, marginal_rigid_information
from ralpmr.phantom.registration_problems import make_problem
from ralpmr.transforms import apply_transform


@pytest.fixture(scope="module")
def bumped():
    """The synthetic gland seen through a window, pulled 3 mm toward the camera under a contact."""
    P = make_problem(0, outlier_fraction=0.2)
    front = apply_transform(P["T_true"], P["center_mri"])
    d = P["data_points"].copy()
    keep = np.hypot(d[:, 0] - front[0], d[:, 1] - front[1]) < 16.0
    b = front[:2] + np.array([8.0, 0.0])
    g = np.exp(-((d[:, 0] - b[0]) ** 2 + (d[:, 1] - b[1]) ** 2) / (2.0 * 7.0**2))
    d[:, 2] -= 3.0 * g * ~P["is_outlier"]
    under = keep & (np.hypot(d[:, 0] - b[0], d[:, 1] - b[1]) < 2.0)
    contact = d[under][np.argmin(d[under][:, 2])][None, :]
    blind = register_surface(
        P["model_points"],
        P["model_normals"],
        d[keep],
        data_pixels=P["data_pixels"][keep],
        image_size=P["image_size"],
        K=P["K"],
        target_mri=P["tumour_mri"],
    )
    return P, d[keep], contact, blind.T_mri_to_camera


def test_contacts_along_a_jaw_make_one_field_and_far_ones_their_own():
    jaw = np.array([[0.0, 0.0, 80.0], [2.0, 0.0, 80.0], [4.0, 0.0, 80.0], [40.0, 0.0, 80.0]])
    centres = contact_centres(jaw, merge_mm=7.0)
    np.testing.assert_allclose(centres, [[2.0, 0.0, 80.0], [40.0, 0.0, 80.0]])
    assert contact_centres(np.zeros((0, 3)), 7.0).shape == (0, 3)


def test_the_joint_fit_finds_the_retraction_and_undoes_the_turn_it_caused(bumped):
    P, d, contact, T_blind = bumped
    m, n = P["model_points"], P["model_normals"]
    tree = ModelIndex(m, reach=3.0)
    rot_blind = transform_errors(T_blind, P["T_true"], P["tumour_mri"])[0]
    fit = fit_pose_with_retractions(T_blind, lambda T: _pairs(T, tree, m, n, d, 2.0), contact, iterations=40)
    assert fit is not None
    rot_joint = transform_errors(fit["T"], P["T_true"], P["tumour_mri"])[0]
    toward_camera = -contact[0] / np.linalg.norm(contact[0])
    pull = float(fit["amplitudes_mm"][0] @ toward_camera)
    assert rot_blind > 5.0 and rot_joint < 0.5 * rot_blind
    assert 1.0 < pull < 4.5  # 3 mm pulled toward the camera (the field's width is not the bump's)
    # marginalising the field can only lose rigid information
    H = fit["H"] + np.diag(np.r_[np.zeros(6), np.ones(3)])
    lost = H[:6, :6] - marginal_rigid_information(H)
    assert np.linalg.eigvalsh(0.5 * (lost + lost.T)).min() > -1e-6 * np.trace(H)


def test_the_prediction_uses_the_estimate_by_default_and_not_when_switched_off(bumped):
    P, d, contact, T_blind = bumped
    args = (T_blind, P["model_points"], P["model_normals"], d, P["tumour_mri"])
    off = predict_registration_error(
        *args, probe=False, contact_points=contact, params=ConfidenceParams(estimate_deformation=False)
    )
    on = predict_registration_error(*args, probe=False, contact_points=contact)
    assert "estimated_deformation" not in off
    est = on["estimated_deformation"]
    assert est["schur_rotation_deg"] >= on["covariance_rotation_deg"] * 0.999
    assert est["bias_rotation_deg"] > 2.0  # the rigid pose's turn, seen as the bump's bias
    if est["well_determined"]:
        assert on["predicted_rotation_deg"] >= est["bias_rotation_deg"]
