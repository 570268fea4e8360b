"""The phantom's analytic solids: meshes are watertight and lie exactly on their implicit surfaces."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from ralpmr.phantom.anatomy import ORGAN_ORDER, make_anatomy, mesh_centroid
from ralpmr.phantom.camera import make_stereo_calibration, pixel_ray_grid, project, undistort_pixels
from ralpmr.phantom.shapes import StarShape, Tube, sample_surface, slice_mesh, smooth_curve


def test_star_shape_mesh_is_watertight_and_on_surface():
    s = StarShape([1.0, 2.0, 3.0], [20, 15, 17], exponent=2.4, taper=0.1, bumps=[([1, 1, 0], 0.1, 0.4)])
    m = s.mesh(4)
    tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    assert np.abs(s.implicit(m.vertices)).max() < 1e-9
    assert s.implicit(np.array([[1.0, 2.0, 3.0]]))[0] < 0  # the centre is inside
    assert s.implicit(np.array([[60.0, 2.0, 3.0]]))[0] > 0


def test_ellipsoid_matches_closed_form():
    s = StarShape([0, 0, 0], [3, 4, 5])
    u = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(s.radius(u), [3, 4, 5])
    m = s.mesh(5)
    assert abs(abs(trimesh.Trimesh(m.vertices, m.faces).volume) - 4 / 3 * np.pi * 60) / (80 * np.pi) < 2e-3


def test_tube_is_a_capsule():
    t = Tube(smooth_curve(np.array([[0, 0, 0], [10, 2, 0], [20, 0, 5]]), step=0.5), 2.0)
    m = t.mesh()
    tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    assert np.abs(t.implicit(m.vertices)).max() < 0.01
    # A straight capsule's volume is known exactly.
    straight = Tube(np.linspace([0, 0, 0], [0, 0, 30], 61), 3.0)
    vol = trimesh.Trimesh(*(lambda mm: (mm.vertices, mm.faces))(straight.mesh(ring=96, cap_rings=24))).volume
    exact = np.pi * 9 * 30 + 4 / 3 * np.pi * 27
    assert abs(vol - exact) / exact < 0.01


def test_slice_of_sphere_is_a_circle():
    s = StarShape([0, 0, 0], [10, 10, 10])
    loops = slice_mesh(s.mesh(5), 6.0)
    assert len(loops) == 1
    r = np.linalg.norm(loops[0][:, :2], axis=1)
    assert np.all(np.abs(r - 8.0) < 0.02) and np.all(loops[0][:, 2] == 6.0)
    assert slice_mesh(s.mesh(3), 10.5) == []


def test_surface_samples_lie_on_mesh():
    s = StarShape([0, 0, 0], [10, 8, 6])
    m = s.mesh(4)
    p = sample_surface(m, 2000, np.random.default_rng(0))
    tm = trimesh.Trimesh(m.vertices, m.faces)
    # Points on a triangle of the mesh: their barycentric reconstruction is exact.
    _, dist, _ = trimesh.proximity.closest_point_naive(tm, p[:200])
    assert dist.max() < 1e-9


def test_anatomy_is_deterministic_and_plausible():
    a, b = make_anatomy(5), make_anatomy(5)
    assert np.array_equal(a.organs["prostate"].mesh(3).vertices, b.organs["prostate"].mesh(3).vertices)
    c = make_anatomy(6)
    assert not np.allclose(a.prostate_center, c.prostate_center)
    meshes = a.meshes()
    assert set(meshes) == set(ORGAN_ORDER)
    ext = meshes["prostate"].vertices.max(0) - meshes["prostate"].vertices.min(0)
    assert 34 < ext[0] < 50 and 24 < ext[1] < 38 and 28 < ext[2] < 44  # ~40 x 30 x 35 mm
    pc = mesh_centroid(meshes["prostate"])
    assert mesh_centroid(meshes["bladder"])[2] > pc[2] + 15  # bladder superior
    assert mesh_centroid(meshes["rectum"])[1] > pc[1] + 15  # rectum posterior
    assert mesh_centroid(meshes["seminal_vesicles"])[1] > pc[1] and mesh_centroid(meshes["seminal_vesicles"])[2] > pc[2]
    assert mesh_centroid(meshes["nvb_left"])[0] > pc[0] > mesh_centroid(meshes["nvb_right"])[0]  # LPS: +x is left
    # Tumour: 8-12 mm, inside the prostate, near its capsule.
    tv = meshes["tumor_1"].vertices
    assert 7 < (tv.max(0) - tv.min(0)).max() < 14
    f = a.organs["prostate"].implicit(tv)
    assert f.max() < 0 and f.max() > -2.5


def test_camera_projection_inverts_undistortion():
    cal = make_stereo_calibration(np.random.default_rng(1))
    assert 4.5 < cal.baseline_mm < 5.5 and 1000 <= cal.left.K[0, 0] <= 1200
    uv = np.array([[0.0, 0.0], [1279.0, 1023.0], [640.0, 512.0], [100.0, 900.0]])
    xy = undistort_pixels(uv, cal.left)
    back = project(np.column_stack([xy * 10.0, np.full(len(xy), 10.0)]), cal.left)  # a ray 10 mm out
    np.testing.assert_allclose(back, uv, atol=1e-8)
    import cv2

    P = np.column_stack([xy * 50, np.full(len(xy), 50.0)])
    cv_uv, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cal.left.K, cal.left.dist)
    np.testing.assert_allclose(cv_uv.reshape(-1, 2), uv, atol=1e-8)
    grid = pixel_ray_grid(cal.left, (8, 6), border=1)
    assert grid.shape == (8, 10, 2)


@pytest.mark.parametrize("seed", [0, 11])
def test_converged_stereo_geometry(seed):
    cal = make_stereo_calibration(np.random.default_rng(seed))
    centre_right = -cal.R.T @ cal.T
    assert centre_right[0] > 4.5  # right camera to the right
    z_right_in_left = cal.R.T @ [0, 0, 1.0]
    toe_in = np.degrees(np.arctan2(-z_right_in_left[0], z_right_in_left[2]))
    assert 0.9 < toe_in < 2.1  # optical axes converge in front
