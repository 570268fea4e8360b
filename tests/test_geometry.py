import numpy as np
import pytest

from ralpmr.geometry import finite_rows, mesh_centroid, vertex_normals
from ralpmr.shape.icosphere import geodesic_dome


def test_sphere_normals_point_outwards_and_centroid_is_the_centre():
    V, F = geodesic_dome(8)
    V = 10.0 * V + [1.0, -2.0, 3.0]
    n = vertex_normals(V, F)
    radial = (V - [1.0, -2.0, 3.0]) / 10.0
    assert np.min(np.einsum("ij,ij->i", n, radial)) > 0.99
    np.testing.assert_allclose(mesh_centroid(V, F), [1.0, -2.0, 3.0], atol=1e-9)


def test_open_mesh_and_isolated_vertex():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]], float)
    F = np.array([[0, 1, 2]])
    n = vertex_normals(V, F)
    np.testing.assert_allclose(n[:3], [[0, 0, 1]] * 3)
    np.testing.assert_allclose(n[3], [0, 0, 1])  # on no face: a defined default
    assert mesh_centroid(V, F) == pytest.approx(V.mean(axis=0))


def test_finite_rows_is_the_rowwise_all_of_isfinite():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(200, 3))
    P[rng.integers(0, 200, 30), rng.integers(0, 3, 30)] = np.nan
    P[5, 2], P[7, 0] = np.inf, -np.inf
    assert np.array_equal(finite_rows(P), np.isfinite(P).all(axis=1))
    assert not finite_rows(P)[[5, 7]].any()
