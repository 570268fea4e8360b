"""Image-space Delaunay mesh with long / thin triangle filters."""

from __future__ import annotations

import numpy as np
import pytest

from ralpmr.stereo.mesh import MeshParams, delaunay_2d, image_uv, triangle_angles_deg, triangulate_image_points


def _grid(n=30, step=5.0):
    g = np.stack(np.meshgrid(np.arange(n) * step, np.arange(n) * step), -1).reshape(-1, 2)
    return g


def test_delaunay_matches_scipy_on_random_points():
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 100, (500, 2))
    ours = {tuple(sorted(t)) for t in delaunay_2d(pts)}
    ref = {tuple(sorted(t)) for t in Delaunay(pts).simplices}
    assert ours <= ref and len(ours) >= 0.98 * len(ref)  # OpenCV may leave out hull slivers


def test_full_grid_gives_two_triangles_per_cell():
    px = _grid(20)
    faces = delaunay_2d(px)
    assert len(faces) == 2 * 19 * 19
    assert len(np.unique(faces)) == len(px)


def test_depth_step_triangles_are_removed():
    px = _grid(30)
    z = np.where(px[:, 0] < 70, 50.0, 70.0)  # a 20 mm step between two flat patches
    pts = np.column_stack([px * 0.1, z])
    faces, info = triangulate_image_points(px, pts, MeshParams())
    assert info["delaunay"] == 2 * 29 * 29
    zf = z[faces]
    assert np.all(zf.max(axis=1) - zf.min(axis=1) == 0)  # no triangle spans the step
    assert info["dropped_long"] == 2 * 29


def test_thin_triangles_are_removed():
    px = np.array([[0, 0], [10, 0], [5, 8], [5, -8]], float)
    pts = np.column_stack([px, [0, 0, 0, 0.0]])
    pts[3, 2] = 0.0
    faces, _ = triangulate_image_points(px, pts, MeshParams(max_edge_mm=100, min_angle_deg=10))
    assert len(faces) == 2
    pts[2] = [5, 0.5, 0]  # squash one triangle to a sliver in 3-D
    faces, info = triangulate_image_points(px, pts, MeshParams(max_edge_mm=100, min_angle_deg=10))
    assert len(faces) == 1 and info["dropped_thin"] == 1


def test_angles_and_uv():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    np.testing.assert_allclose(np.sort(triangle_angles_deg(pts, np.array([[0, 1, 2]]))[0]), [45, 45, 90])
    np.testing.assert_allclose(image_uv(np.array([[0.0, 0.0], [99.0, 49.0]]), (100, 50)), [[0.005, 0.01], [0.995, 0.99]])


def test_too_few_points():
    faces, info = triangulate_image_points(np.zeros((2, 2)), np.zeros((2, 3)))
    assert faces.shape == (0, 3) and info["delaunay"] == 0


def test_lattice_delaunay_triangles_are_delaunay():
    """Every lattice triangle has an empty circumcircle (no other kept point strictly inside)."""
    from ralpmr.stereo.mesh import lattice_delaunay

    rng = np.random.default_rng(3)
    px = _grid(25, 5.0) + 2.0
    px = px[rng.random(len(px)) < 0.8]
    faces = lattice_delaunay(px, 5.0)
    a, b, c = px[faces[:, 0]], px[faces[:, 1]], px[faces[:, 2]]
    # circumcentres of right isosceles triangles: midpoint of the hypotenuse
    d = 2 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
    ux = ((a ** 2).sum(1) * (b[:, 1] - c[:, 1]) + (b ** 2).sum(1) * (c[:, 1] - a[:, 1]) + (c ** 2).sum(1) * (a[:, 1] - b[:, 1])) / d
    uy = ((a ** 2).sum(1) * (c[:, 0] - b[:, 0]) + (b ** 2).sum(1) * (a[:, 0] - c[:, 0]) + (c ** 2).sum(1) * (b[:, 0] - a[:, 0])) / d
    centre = np.stack([ux, uy], 1)
    r2 = ((a - centre) ** 2).sum(1)
    from scipy.spatial import cKDTree

    inside = cKDTree(px).query_ball_point(centre, np.sqrt(r2) - 1e-6)
    assert all(len(i) == 0 for i in inside)
    # no two triangles overlap: total area equals the area of the union of covered half-cells
    u, v = b - a, c - a
    area = 0.5 * np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
    assert np.allclose(area, 12.5)
    assert len({tuple(sorted(f)) for f in faces}) == len(faces)
    # a subset of some Delaunay triangulation: same count as scipy's triangles with edges ≤ a cell diagonal
    from scipy.spatial import Delaunay

    s = Delaunay(px + rng.normal(0, 1e-6, px.shape)).simplices
    e = np.max([np.linalg.norm(px[s[:, i]] - px[s[:, (i + 1) % 3]], axis=1) for i in range(3)], axis=0)
    assert len(faces) == int((e < 5 * np.sqrt(2) + 1e-3).sum())


def test_faces_point_at_the_camera():
    px = _grid(10) + 2.0
    pts = np.column_stack([(px - 25) * 0.1, np.full(len(px), 50.0)])
    for step in (None, 5.0):
        faces, _ = triangulate_image_points(px, pts, grid_step=step)
        a, b, c = pts[faces[:, 0]], pts[faces[:, 1]], pts[faces[:, 2]]
        assert np.all(np.cross(b - a, c - a)[:, 2] < 0)  # normal toward −z, the camera


def test_lattice_rejects_off_lattice_pixels():
    from ralpmr.stereo.mesh import lattice_delaunay

    with pytest.raises(ValueError, match="lattice"):
        lattice_delaunay(np.array([[0, 0], [5, 0], [2.5, 5]]), 5.0)
