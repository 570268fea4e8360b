"""Small non-rigid refinement after the rigid registration (known deformations of synthetic data)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from ralpmr.register import NonRigidOptions, RegistrationOptions, register_surface, voxel_downsample
from ralpmr.register.nonrigid import farthest_point_sample, refine_nonrigid
from ralpmr.phantom.registration_problems import add_front_bump, make_problem
from ralpmr.transforms import apply_transform, make_transform


@pytest.fixture(scope="module")
def problem():
    return make_problem(0, noise_mm=0.3, outlier_fraction=0.0)


def test_recovers_a_known_bump_and_leaves_the_back_alone(problem):
    P = problem
    d, bump, front = add_front_bump(P)
    m, n = voxel_downsample(P["model_points"], 1.0, P["model_normals"])
    dv, counts = voxel_downsample(d, 2.0, return_counts=True)
    nr = refine_nonrigid(P["T_true"], m, n, dv, counts)
    assert nr.mean_residual_after_mm < 0.5 * nr.mean_residual_before_mm, nr.summary(m)
    assert nr.displacement_at(front[None])[0] == pytest.approx(1.5, abs=0.4)
    on_bump = bump(m) > 0.3
    assert np.abs(nr.displacement_at(m[on_bump]) - bump(m[on_bump])).mean() < 0.2
    back = apply_transform(P["T_true"], m)[:, 2] > np.median(apply_transform(P["T_true"], m)[:, 2]) + 5.0
    assert np.abs(nr.displacement_at(m[back])).max() < 0.75
    deformed = nr.deform(m, n)
    assert deformed.shape == m.shape and np.isfinite(deformed).all()


def test_undeformed_data_gives_almost_no_deformation(problem):
    P = problem
    m, n = voxel_downsample(P["model_points"], 1.0, P["model_normals"])
    dv, counts = voxel_downsample(P["data_points"], 2.0, return_counts=True)
    nr = refine_nonrigid(P["T_true"], m, n, dv, counts)
    summary = nr.summary(m)
    assert summary["p95_displacement_mm"] < 0.3, summary
    assert summary["mean_residual_after_mm"] <= summary["mean_residual_before_mm"] + 1e-6


def test_displacement_is_bounded(problem):
    P = problem
    d, _, _ = add_front_bump(P, height_mm=8.0)
    nr = refine_nonrigid(
        P["T_true"], P["model_points"], P["model_normals"], d, options=NonRigidOptions(max_displacement_mm=2.0)
    )
    assert np.abs(nr.displacement_at(P["model_points"])).max() <= 2.0 + 1e-9


def test_a_similarity_pose_is_refused(problem):
    P = problem
    T = P["T_true"] @ make_transform(np.eye(3) * 1.1, np.zeros(3))
    with pytest.raises(ValueError, match="rigid"):
        refine_nonrigid(T, P["model_points"], P["model_normals"], P["data_points"])


def test_farthest_point_sample_spreads_the_controls():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(3000, 3)) * 10
    fps = p[farthest_point_sample(p, 40)]
    rand = p[rng.choice(len(p), 40, replace=False)]

    def min_gap(x):
        return cKDTree(x).query(x, k=2)[0][:, 1].min()

    assert min_gap(fps) > 2.0 * min_gap(rand)
    assert len(np.unique(farthest_point_sample(p, 40))) == 40


def test_register_surface_keeps_the_rigid_pose(problem):
    P = problem
    d, _, _ = add_front_bump(P)
    kw = dict(T_init=P["T_true"], data_pixels=P["data_pixels"], image_size=P["image_size"], K=P["K"])
    rigid = register_surface(P["model_points"], P["model_normals"], d, **kw)
    both = register_surface(
        P["model_points"],
        P["model_normals"],
        d,
        options=RegistrationOptions(nonrigid=NonRigidOptions(enabled=True)),
        **kw,
    )
    assert rigid.ok and both.ok
    np.testing.assert_allclose(both.T_mri_to_camera, rigid.T_mri_to_camera)
    out = both.to_dict()
    assert out["nonrigid"]["mean_residual_after_mm"] < out["nonrigid"]["mean_residual_before_mm"]
    assert out["nonrigid"]["max_displacement_mm"] <= 3.0
    assert both.nonrigid.surface_camera.shape[1] == 3
    assert "nonrigid" not in rigid.to_dict()
