"""Nerve-sparing distances: tumour → capsule and tumour → NVB on shapes with known gaps."""

from __future__ import annotations

import numpy as np
import pytest

from ralpmr.shape.icosphere import geodesic_dome
from ralpmr.shape.measure import closest_points_on_mesh, nerve_sparing_measurements, surface_gap


def sphere(radius, centre, frequency=24):
    V, F = geodesic_dome(frequency)
    return V * radius + np.asarray(centre, float), F


def test_closest_points_lie_on_the_sphere_along_the_ray():
    V, F = sphere(10.0, (0, 0, 0))
    P = np.array([[20.0, 0, 0], [0, -30.0, 0]])
    closest, d = closest_points_on_mesh(P, V, F)
    np.testing.assert_allclose(d, [10.0, 20.0], atol=0.05)
    np.testing.assert_allclose(closest, [[10, 0, 0], [0, -10, 0]], atol=0.05)


def test_gap_between_two_spheres_and_its_end_points():
    d, a, b = surface_gap(sphere(5.0, (0, 0, 0)), sphere(3.0, (0, 12.0, 0)))
    assert d == pytest.approx(4.0, abs=0.05)
    np.testing.assert_allclose(a, [0, 5, 0], atol=0.3)
    np.testing.assert_allclose(b, [0, 9, 0], atol=0.3)
    assert np.linalg.norm(b - a) == pytest.approx(d, abs=1e-6)


def test_tumour_to_capsule_and_to_each_nvb():
    meshes = {
        "prostate": sphere(20.0, (0, 0, 0)),
        "tumor_1": sphere(4.0, (10.0, 0, 0)),  # 6 mm from the capsule on its left side
        "nvb_left": sphere(2.0, (25.0, 0, 0)),  # 25 - 4 - 2 - 10 = 9 mm from the tumour
        "nvb_right": sphere(2.0, (-25.0, 0, 0)),  # 25 + 10 - 4 - 2 = 29 mm
        "bladder": sphere(10.0, (0, 0, 40.0)),  # not measured
    }
    m = {e["name"]: e for e in nerve_sparing_measurements(meshes)}
    assert list(m) == ["tumor_1 → capsule", "tumor_1 → nvb_left", "tumor_1 → nvb_right"]
    assert m["tumor_1 → capsule"]["distance_mm"] == pytest.approx(6.0, abs=0.1)
    assert m["tumor_1 → capsule"]["kind"] == "capsule" and m["tumor_1 → capsule"]["to"] == "prostate"
    assert m["tumor_1 → nvb_left"]["distance_mm"] == pytest.approx(9.0, abs=0.1)
    assert m["tumor_1 → nvb_right"]["distance_mm"] == pytest.approx(29.0, abs=0.1)
    end = np.array(m["tumor_1 → capsule"]["to_point_mri"])
    assert np.linalg.norm(end) == pytest.approx(20.0, abs=0.1) and end[0] > 19.0


def test_no_tumour_no_measurements():
    assert nerve_sparing_measurements({"prostate": sphere(20.0, (0, 0, 0))}) == []
