"""The one residual scorer: same transform, same numbers; JSON-ready when nothing is an inlier."""

from __future__ import annotations

import numpy as np
import pytest

from ralpmr.pipeline.records import Preop
from ralpmr.pipeline.score import score_registration
from ralpmr.register.result import INLIER_THRESHOLD_MM
from ralpmr.shape.icosphere import geodesic_dome
from ralpmr.transforms import make_transform


def _preop():
    V, F = geodesic_dome(16)
    V = np.asarray(V)
    return Preop(meta={}, meshes={"prostate": (V * 20.0, np.asarray(F))}, points={"prostate": V * 20.0},
                 normals={"prostate": V})


def test_points_on_the_surface_score_zero_and_the_same_twice():
    preop = _preop()
    T = make_transform(np.eye(3), [0.0, 0.0, 100.0])
    V = preop.meshes["prostate"][0]
    points = V[::3] * 1.001 + [0.0, 0.0, 100.0]
    a, ra = score_registration(preop, T, points)
    b, rb = score_registration(preop, T, points)
    assert a == b and np.array_equal(ra, rb)
    assert a["mean_residual_mm"] == pytest.approx(0.02, abs=1e-4)  # 0.1 % of the 20 mm radius outside
    assert a["inlier_fraction"] == 1.0 and len(ra) == len(points)


def test_the_bounded_search_keeps_every_number_of_the_full_one():
    """Residuals under the inlier threshold are the exact ones; the summary is the full scorer's."""
    from ralpmr.register import surface_residuals
    from ralpmr.register.result import residual_summary

    preop = _preop()
    T = make_transform(np.eye(3), [0.0, 0.0, 100.0])
    rng = np.random.default_rng(5)
    V = preop.meshes["prostate"][0][::2]
    points = V * rng.uniform(0.85, 1.3, (len(V), 1)) + [0.0, 0.0, 100.0]
    points = np.concatenate([points, rng.uniform(-60, 60, (500, 3)) + [0.0, 0.0, 100.0]])
    as_stored = points.astype(np.float32).astype(float)  # as points.ply keeps them
    full = surface_residuals(T, preop.points["prostate"], preop.normals["prostate"], as_stored)
    summary, r = score_registration(preop, T, points)
    near = full < INLIER_THRESHOLD_MM
    assert 0.1 < near.mean() < 0.9
    np.testing.assert_array_equal(r[near], full[near])
    assert np.all(r[~near] == INLIER_THRESHOLD_MM)
    assert summary == pytest.approx(residual_summary(full))


def test_no_inliers_gives_none_not_nan():
    preop = _preop()
    summary, r = score_registration(preop, np.eye(4), np.array([[0.0, 0.0, 500.0]]))
    assert summary["mean_residual_mm"] is None and summary["inlier_fraction"] == 0.0 and r[0] == INLIER_THRESHOLD_MM
    empty, r0 = score_registration(preop, np.eye(4), np.empty((0, 3)))
    assert empty["inlier_fraction"] == 0.0 and len(r0) == 0
