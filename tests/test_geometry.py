import numpy as np
import pytest

from ralpmr.geometry import mesh_centroid, vertex_normals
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
