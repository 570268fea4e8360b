"""Hybrid ESQ + RBF model: fits of synthetic and real contours, parameter budget, closed meshes."""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh

from conftest import shared
from ralpmr.shape.hybrid import HybridModel, fit_hybrid, polygon_area_centroid, rbf_frequencies_for_budget
from ralpmr.shape.metrics import error_summary, point_to_mesh_distance, symmetric_surface_distance
from ralpmr.shape.rbf import fit_rbf
from ralpmr.shape.icosphere import geodesic_dome
from ralpmr.transforms import rotation_from_euler_deg

ROT = rotation_from_euler_deg(20, -15, 35)
CENTRE = np.array([5.0, -12.0, 40.0])


def pear(z, t):
    """A tapered, lopsided gland: cross-section semi-axes shrink towards the apex (z < 0)."""
    c = 18.0
    s = np.sqrt(np.clip(1 - (z / c) ** 2, 0, None))
    a = (22.0 + 4.0 * z / c) * s
    b = (15.0 + 2.0 * np.sin(t) * (z > -10)) * s
    shift = 2.0 * (z / c) ** 2
    return np.column_stack([a * np.cos(t), b * np.sin(t) + shift, np.full_like(t, z)])


def pear_contours(spacing=3.0):
    """Axial contours (LPS z slices) of the pear, rotated obliquely in LPS."""
    truth = np.vstack([pear(np.full(200, z), np.linspace(0, 2 * np.pi, 200, endpoint=False)) for z in np.linspace(-17.99, 17.99, 240)])
    truth = truth @ ROT.T + CENTRE
    # cut the rotated surface with LPS-axial planes by contouring a rasterised mask slice by slice
    from skimage.measure import find_contours

    inv = ROT.T
    contours = []
    px = 0.25
    g = np.arange(-40, 40, px)
    X, Y = np.meshgrid(g, g, indexing="ij")
    for zw in np.arange(CENTRE[2] - 30, CENTRE[2] + 30, spacing):
        p = np.column_stack([X.ravel() + CENTRE[0], Y.ravel() + CENTRE[1], np.full(X.size, zw)])
        q = (p - CENTRE) @ inv.T
        zz = q[:, 2]
        s2 = 1 - (zz / 18.0) ** 2
        ok = s2 > 0
        s = np.sqrt(np.where(ok, s2, 0))
        a = (22.0 + 4.0 * zz / 18.0) * s
        shift = 2.0 * (zz / 18.0) ** 2
        ang = np.arctan2((q[:, 1] - shift) / np.maximum(15.0 * s, 1e-9), q[:, 0] / np.maximum(a, 1e-9))
        b = (15.0 + 2.0 * np.sin(ang) * (zz > -10)) * s
        inside = ok & ((q[:, 0] / np.maximum(a, 1e-9)) ** 2 + ((q[:, 1] - shift) / np.maximum(b, 1e-9)) ** 2 <= 1)
        m = inside.reshape(X.shape).astype(float)
        if m.sum() < 20:
            continue
        for c in find_contours(np.pad(m, 1), 0.5):
            xy = (c - 1) * px - 40
            contours.append(np.column_stack([xy[:, 0] + CENTRE[0], xy[:, 1] + CENTRE[1], np.full(len(xy), zw)]))
    return contours, truth


@pytest.fixture(scope="module")
def pear_case():
    return pear_contours()


def test_hybrid_fits_contours_and_the_true_surface(pear_case):
    contours, truth = pear_case
    pts = np.vstack(contours)
    model = fit_hybrid(contours)
    assert model.n_params == 6 + 36 + 12 + 42 + 162 == 258
    V, F = model.reconstruct(32)
    mesh = trimesh.Trimesh(V, F, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    err = error_summary(point_to_mesh_distance(pts, V, F))
    assert err["mean"] < 0.1 and err["p95"] < 0.3
    sym = symmetric_surface_distance(V, F, truth)
    assert sym["mean"] < 0.3
    # equation 1: F^(ε1/2) + G = 1 on the reconstructed surface
    assert np.allclose(model.implicit(V), 1.0, atol=1e-6)
    # the ESQ alone (the ablation) is clearly worse
    esq = fit_hybrid(contours, rbf_frequencies=())
    assert esq.n_params == 42
    Ve, Fe = esq.reconstruct(32)
    assert point_to_mesh_distance(pts, Ve, Fe).mean() > 2 * err["mean"]


def test_pose_is_kept_and_the_model_serialises(pear_case):
    contours, _ = pear_case
    model = fit_hybrid(contours)
    _, centre = polygon_area_centroid(contours)
    assert np.allclose(model.centre, centre)
    assert np.allclose(model.rotation.T @ model.rotation, np.eye(3)) and np.linalg.det(model.rotation) == pytest.approx(1.0)
    again = HybridModel.from_dict(model.to_dict())
    V1, _ = model.reconstruct(8)
    V2, _ = again.reconstruct(8)
    assert np.allclose(V1, V2)


def test_parameter_budget_controls_the_rbf_hierarchy(pear_case):
    contours, _ = pear_case
    assert rbf_frequencies_for_budget(300, 36) == (1, 2, 4)
    assert rbf_frequencies_for_budget(100, 36) == (1, 2)
    small = fit_hybrid(contours, max_params=100)
    assert small.n_params <= 100 and small.info["rbf_frequencies"] == [1, 2]
    big = fit_hybrid(contours, max_params=900)
    assert 600 < big.n_params <= 900


def test_rbf_levels_reduce_the_residual():
    u, _ = geodesic_dome(12)
    target = 0.1 * np.exp(-((1 - u @ np.array([0, 0.6, 0.8])) / 0.05) ** 2) + 0.02 * u[:, 0]
    coarse = fit_rbf(u, target, (1,))
    fine = fit_rbf(u, target, (1, 2, 4))
    e1 = np.abs(coarse(u) - target).mean()
    e3 = np.abs(fine(u) - target).mean()
    assert e3 < 0.3 * e1 and fine.n_params == 216


def test_too_few_points():
    with pytest.raises(ValueError):
        fit_hybrid([np.zeros((5, 3))])
    tiny = [np.column_stack([3 * np.cos(t), 2 * np.sin(t), np.full(8, z)]) for z in (0.0, 1.5, 3.0) for t in [np.linspace(0, 6.2, 8)]]
    assert fit_hybrid(tiny).n_params == 258  # fewer points than ESQ unknowns: still fitted


def test_real_msd_gland_meets_the_targets():
    from ralpmr.io.nifti import label_contours, read_label_volume

    vol = read_label_volume(shared("msd-prostate-00-zonal-label") / "mask_00.nii")
    contours = label_contours(vol, [1, 2])
    t0 = time.perf_counter()
    model = fit_hybrid(contours)
    V, F = model.reconstruct(32)
    seconds = time.perf_counter() - t0
    err = error_summary(point_to_mesh_distance(np.vstack(contours), V, F))
    assert model.n_params <= 300
    assert err["mean"] <= 0.30
    assert seconds > 0  # its size is a figure of benchmarks/shape_fit.py: timed assertions make CI flaky
    # the model's volume matches the label's 47.3 mL
    assert trimesh.Trimesh(V, F).volume / 1000 == pytest.approx(47.3, rel=0.05)
