"""Poisson meshing from contours (distance volume → isosurface normals → Poisson → trim)."""

from __future__ import annotations

import numpy as np
import pytest

from ralpmr.shape.metrics import point_to_mesh_distance, symmetric_surface_distance
from ralpmr.shape.poisson import SliceFrame, contour_distance_volume, poisson_mesh


def centre_line(z):
    return np.array([5 * np.sin(z / 15), 2 * np.cos(z / 10), z])


def tube(z_values, radius=1.5, n=40):
    out = []
    for z in z_values:
        t = np.linspace(0, 2 * np.pi, n, endpoint=False)
        c = centre_line(z)
        out.append(np.column_stack([c[0] + radius * np.cos(t), c[1] + radius * np.sin(t), np.full(n, z)]))
    return out


def test_curved_thin_tube_like_a_neurovascular_bundle():
    contours = tube(np.arange(-15, 16, 3.0))
    truth = np.vstack(tube(np.linspace(-15, 15, 300), n=100))
    V, F, info = poisson_mesh(contours, normal=[0, 0, 1])
    assert info["n_slices"] == 11 and info["slice_step_mm"] == pytest.approx(3.0)
    d = point_to_mesh_distance(np.vstack(contours), V, F)
    assert d.mean() < 0.1 and d.max() < 0.5
    sym = symmetric_surface_distance(V, F, truth)
    assert sym["ref_to_mesh"] < 0.3
    # trimmed to the contours' extent: nothing beyond the end caps (half a slice + margin)
    assert V[:, 2].min() > -15 - 3.0 and V[:, 2].max() < 15 + 3.0


def test_the_same_contours_give_the_same_mesh_every_time():
    # the threaded Poisson solve gave other vertices on most runs (pre-op not reproducible)
    contours = tube(np.arange(-15, 16, 3.0))
    first = poisson_mesh(contours, normal=[0, 0, 1])
    for _ in range(4):
        again = poisson_mesh(contours, normal=[0, 0, 1])
        np.testing.assert_array_equal(again[0], first[0])
        np.testing.assert_array_equal(again[1], first[1])


def test_distance_volume_is_zero_inside_and_grows_outside():
    contours = tube([0.0, 3.0], radius=2.0)
    frame = SliceFrame.from_normal([0, 0, 1])
    vol, geo = contour_distance_volume(contours, frame, pixel_mm=0.25)
    assert vol.shape[0] == 2 and np.allclose(geo["planes"], [0.0, 3.0])
    assert (vol == 0).sum(axis=(1, 2)) == pytest.approx(np.full(2, np.pi * 8**2), rel=0.1)  # radius 8 px
    assert vol.max() > 5


def test_two_lobes_on_each_slice_stay_two_lobes():
    lobes = []
    for z in np.arange(0, 13, 3.0):
        t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
        for cx in (-8.0, 8.0):
            lobes.append(np.column_stack([cx + 3 * np.cos(t), 2 * np.sin(t), np.full(40, z)]))
    V, F, _ = poisson_mesh(lobes, normal=[0, 0, 1])
    assert point_to_mesh_distance(np.vstack(lobes), V, F).mean() < 0.15
    assert not np.any((np.abs(V[:, 0]) < 3.0) & (np.abs(V[:, 1]) < 1.0))  # no bridge between them


def test_needs_two_slices():
    with pytest.raises(ValueError, match="2 slices"):
        poisson_mesh(tube([0.0]), normal=[0, 0, 1])
