"""Geodesic domes: vertex/face counts, closed outward meshes, nesting of the RBF centre hierarchy."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from ralpmr.shape.icosphere import dome_vertex_count, frequency_for_points, geodesic_dome, mean_edge_angle


@pytest.mark.parametrize("freq", [1, 2, 3, 4, 9])
def test_dome_is_a_closed_outward_unit_mesh(freq):
    v, f = geodesic_dome(freq)
    assert len(v) == dome_vertex_count(freq) == 10 * freq**2 + 2
    assert len(f) == 20 * freq**2
    assert np.allclose(np.linalg.norm(v, axis=1), 1.0)
    m = trimesh.Trimesh(v, f, process=False)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    assert m.volume == pytest.approx(4 / 3 * np.pi, rel=0.8 / freq**2)


def test_doubling_frequencies_nest():
    coarse, _ = geodesic_dome(2)
    fine, _ = geodesic_dome(4)
    d = np.min(np.linalg.norm(coarse[:, None] - fine[None], axis=2), axis=1)
    assert d.max() < 1e-9


def test_near_uniform_spacing():
    v, f = geodesic_dome(8)
    e = np.vstack([f[:, [0, 1]], f[:, [1, 2]]])
    ang = np.arccos(np.clip(np.einsum("ij,ij->i", v[e[:, 0]], v[e[:, 1]]), -1, 1))
    assert ang.max() / ang.min() < 1.45  # flat-face subdivision: edges near the 12 original vertices are shorter
    assert mean_edge_angle(8) == pytest.approx(1.107 / 8, rel=0.15)
    assert dome_vertex_count(frequency_for_points(2500)) >= 2500
