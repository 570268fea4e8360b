"""The occluding contour (``ralpmr.register._contour``): depth steps, rim residuals, their use in the fit."""

from __future__ import annotations

import numpy as np
import pytest

from ralpmr.register._contour import ContourTerm, depth_edges
from ralpmr.register._polish import refine_point_to_plane
from ralpmr.register._step import apply_step, plane_jacobian
from ralpmr.register.confidence import predict_registration_error
from ralpmr.transforms import apply_transform, make_transform

K = np.array([[1000.0, 0.0, 320.0], [0.0, 1000.0, 240.0], [0.0, 0.0, 1.0]])
CENTRE = np.array([0.0, 0.0, 80.0])  # a 15 mm sphere 80 mm in front of the camera, a plane at 100 mm
RADIUS, PLANE_Z, STEP = 15.0, 100.0, 4


def _view(gap_px: float = 10.0):
    """The sphere over the plane on a 4 px grid; the grid points within *gap_px* of the silhouette
    are left out (the band a reconstruction leaves unmatched at a depth step)."""
    u, v = np.meshgrid(np.arange(0, 640, STEP, dtype=float), np.arange(0, 480, STEP, dtype=float))
    px = np.column_stack([u.ravel(), v.ravel()])
    rays = np.column_stack([(px[:, 0] - K[0, 2]) / K[0, 0], (px[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(px))])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    b = rays @ CENTRE
    disc = b * b - (CENTRE @ CENTRE - RADIUS**2)
    on_sphere = disc > 0
    depth = np.where(on_sphere, b - np.sqrt(np.maximum(disc, 0.0)), PLANE_Z / rays[:, 2])
    pts = rays * depth[:, None]
    # the silhouette: a circle about the sphere centre's image, at the tangent cone's angle
    c_px = K[:2, :2] @ (CENTRE[:2] / CENTRE[2]) + K[:2, 2]
    sil_r = K[0, 0] * np.tan(np.arcsin(RADIUS / np.linalg.norm(CENTRE)))
    keep = np.abs(np.linalg.norm(px - c_px, axis=1) - sil_r) > gap_px
    return pts[keep], px[keep], on_sphere[keep], c_px, sil_r


def _sphere_model(n: int = 4000):
    k = np.arange(n) + 0.5
    phi, theta = np.arccos(1 - 2 * k / n), np.pi * (1 + 5**0.5) * k
    normals = np.column_stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)])
    return CENTRE + RADIUS * normals, normals  # the model frame is the camera frame at the identity


@pytest.fixture(scope="module")
def scene():
    pts, px, on_sphere, c_px, sil_r = _view()
    edges = depth_edges(pts, px, STEP, np.ones(len(pts), bool), np.ones(len(pts), bool), K)
    return pts, px, on_sphere, c_px, sil_r, edges


def test_depth_edges_lie_on_the_outline_and_face_away_from_the_gland(scene):
    pts, px, on_sphere, c_px, sil_r, edges = scene
    assert len(edges.silhouette_px) > 100
    radial = edges.silhouette_px - c_px
    dist = np.linalg.norm(radial, axis=1)
    assert np.abs(dist - sil_r).max() < 0.75 * STEP  # the middle of the band, to the grid's step
    assert np.median(np.abs(dist - sil_r)) < 1.0
    facing = np.einsum("ij,ij->i", edges.outward, radial / dist[:, None])
    assert facing.min() > 0.75 and np.median(facing) > 0.97  # eight grid directions
    rim_depth = CENTRE[2] - RADIUS**2 / CENTRE[2]
    assert np.all((edges.depth_mm < rim_depth) & (edges.depth_mm > rim_depth - 6.0))  # the near side, inside the band
    steep = depth_edges(pts, px, STEP, np.ones(len(pts), bool), np.ones(len(pts), bool), K, min_step_mm=40.0)
    assert len(steep.silhouette_px) == 0


def test_only_the_near_points_allowed_make_edges(scene):
    pts, px, on_sphere, *_ = scene
    none = depth_edges(pts, px, STEP, ~on_sphere, np.ones(len(pts), bool), K)  # the plane has nothing behind it
    assert len(none.silhouette_px) == 0
    no_far = depth_edges(pts, px, STEP, np.ones(len(pts), bool), on_sphere, K)
    assert len(no_far.silhouette_px) == 0


def test_contour_residuals_vanish_at_the_truth_and_follow_their_jacobian(scene):
    *_, edges = scene
    m, n = _sphere_model()
    term = ContourTerm(edges)
    y, g, r, w = term.evaluate(np.eye(4), m, n)[1]
    assert len(r) > 0.8 * len(edges.silhouette_px)
    assert np.median(np.abs(r)) < 0.1 and w.min() > 0.9
    step = np.array([0.0, 0.0, 0.01, 0.4, -0.3, 0.0])  # a small turn about the view axis and a slide
    loss0, (y0, g0, r0, _) = term.evaluate(np.eye(4), m, n)
    loss1, (_, _, r1, _) = term.evaluate(apply_step(np.eye(4), CENTRE, step), m, n)
    rows0, rows1 = np.flatnonzero(loss0 < 1.0), np.flatnonzero(loss1 < 1.0)  # the edges paired (all within the kernel)
    assert len(rows0) == len(r0) and len(rows1) == len(r1)
    predicted = dict(zip(rows0, r0 - plane_jacobian(y0, CENTRE, g0) @ step))
    both = [k for k in rows1 if k in predicted]
    assert len(both) > 0.8 * len(rows0)
    moved = dict(zip(rows1, r1))
    error = np.array([moved[k] - predicted[k] for k in both])
    assert np.median(np.abs(error)) < 0.1  # the rim is sampled at 1 mm: each edge's nearest point may change
    assert np.median(np.abs([moved[k] for k in both])) > 0.2  # and the slide is seen


def test_many_poses_evaluate_as_each_alone(scene):
    *_, edges = scene
    m, n = _sphere_model()
    term = ContourTerm(edges)
    poses = np.stack(
        [
            np.eye(4),
            make_transform(np.eye(3), np.array([0.7, 0.2, 0.0])),
            apply_step(np.eye(4), CENTRE, np.array([0.05, 0, 0, 0, 0, 0])),
        ]
    )
    for T, (loss, rows, _) in zip(poses, term.paired_many(poses, m, n)):
        alone_loss, alone_rows = term.evaluate(T, m, n)
        assert np.array_equal(loss, alone_loss)
        for a, b in zip(rows, alone_rows):
            assert np.allclose(a, b)


def test_the_contour_pins_a_slide_the_surface_patch_leaves_loose(scene):
    pts, px, on_sphere, c_px, sil_r, edges = scene
    m, n = _sphere_model()
    patch = on_sphere & (np.linalg.norm(px - c_px, axis=1) < 0.2 * sil_r)  # a small patch on the front only
    T_slid = make_transform(np.eye(3), np.array([1.5, -1.0, 0.0]))
    slides = []
    for seed in range(4):
        data = pts[patch] + np.random.default_rng(seed).normal(0.0, 0.5, (int(patch.sum()), 3))
        alone = refine_point_to_plane(T_slid, m, n, data, (4.0, 2.0), 20)
        both = refine_point_to_plane(T_slid, m, n, data, (4.0, 2.0), 20, contour=ContourTerm(edges))
        # a sphere's turns are unseen: what counts is where its centre went
        slides.append([np.linalg.norm(apply_transform(T, CENTRE) - CENTRE) for T in (alone, both)])
    alone_mm, both_mm = np.array(slides).T
    assert both_mm.max() < 0.4
    assert both_mm.mean() < 0.5 * alone_mm.mean()


def test_the_contour_tightens_the_predicted_error(scene):
    pts, px, on_sphere, c_px, sil_r, edges = scene
    m, n = _sphere_model()
    patch = on_sphere & (np.linalg.norm(px - c_px, axis=1) < 0.5 * sil_r)
    data = pts[patch] + np.random.default_rng(1).normal(0.0, 0.5, (int(patch.sum()), 3))
    target = CENTRE + np.array([0.0, 5.0, 0.0])
    without = predict_registration_error(np.eye(4), m, n, data, target, probe=False)
    with_contour = predict_registration_error(np.eye(4), m, n, data, target, probe=False, contour=ContourTerm(edges))
    assert with_contour["contour_pairs"] > 100
    assert with_contour["covariance_tre_mm"] < 0.8 * without["covariance_tre_mm"]
    assert "contour_pairs" not in without


def test_restarts_scored_with_the_contour_carry_its_losses(scene):
    from ralpmr.register._cloud import ModelIndex
    from ralpmr.register._probes import point_losses, refit_point_to_plane

    pts, px, on_sphere, c_px, sil_r, edges = scene
    m, n = _sphere_model()
    data = pts[on_sphere]
    term = ContourTerm(edges)
    tree = ModelIndex(m, reach=3.0)
    slid = make_transform(np.eye(3), np.array([0.8, 0.0, 0.0]))
    ends, settled, losses = refit_point_to_plane(np.stack([np.eye(4), slid]), tree, m, n, data, 2.0, 12, contour=term)
    assert losses.shape == (2, len(data) + len(edges.silhouette_px))
    assert np.allclose(losses, point_losses(ends, tree, m, n, data, 2.0, term), atol=1e-12)
    assert np.linalg.norm(apply_transform(ends[1], CENTRE) - CENTRE) < 0.2  # back to the truth


def test_edges_of_a_subset_of_near_points_are_those_found_with_it(scene):
    pts, px, on_sphere, c_px, *_ = scene
    everything = np.ones(len(pts), bool)
    left = px[:, 0] < c_px[0]
    found = depth_edges(pts, px, STEP, left, everything, K)
    kept = depth_edges(pts, px, STEP, everything, everything, K).near(left)
    assert len(found.silhouette_px) > 50
    assert np.array_equal(found.rows, kept.rows)
    assert np.allclose(found.silhouette_px, kept.silhouette_px) and np.allclose(found.outward, kept.outward)


def test_the_rim_culled_against_the_edges_pairs_as_the_whole_rim(scene, monkeypatch):
    *_, edges = scene
    m, n = _sphere_model()
    poses = np.stack([np.eye(4), make_transform(np.eye(3), np.array([1.2, -0.8, 0.5]))])
    culled = ContourTerm(edges).paired_many(poses, m, n)
    monkeypatch.setattr(ContourTerm, "_near_edges", lambda self, u, bound: np.ones(len(u), bool))
    whole = ContourTerm(edges).paired_many(poses, m, n)
    for (loss_c, rows_c, _), (loss_w, rows_w, _) in zip(culled, whole):
        assert np.array_equal(loss_c, loss_w)
        for a, b in zip(rows_c, rows_w):
            assert np.array_equal(a, b)


def test_pairs_moved_to_another_pose_are_those_found_there_before_the_rim_changes(scene):
    *_, edges = scene
    m, n = _sphere_model()
    term = ContourTerm(edges)
    loss, rows, pairs = term.paired_many(np.eye(4)[None], m, n)[0]
    again_loss, again_rows = term.rows_at(np.eye(4), m, n, pairs)
    assert np.allclose(loss, again_loss, atol=1e-12)
    for a, b in zip(rows, again_rows):
        assert np.allclose(a, b, atol=1e-9)
    step = np.array([0.0, 0.0, 0.01, 0.4, -0.3, 0.0])
    y0, g0, r0, _ = rows
    _, (_, _, r1, _) = term.rows_at(apply_step(np.eye(4), CENTRE, step), m, n, pairs)
    assert len(r1) == len(r0)
    # the same model points, moved: their residuals change as the Jacobian says
    assert np.median(np.abs(r1 - (r0 - plane_jacobian(y0, CENTRE, g0) @ step))) < 0.05
    assert np.median(np.abs(r1)) > 0.2


def test_a_fit_refreshing_its_pairs_every_other_step_still_pins_the_slide(scene):
    pts, px, on_sphere, c_px, sil_r, edges = scene
    m, n = _sphere_model()
    patch = on_sphere & (np.linalg.norm(px - c_px, axis=1) < 0.2 * sil_r)
    data = pts[patch] + np.random.default_rng(0).normal(0.0, 0.5, (int(patch.sum()), 3))
    T_slid = make_transform(np.eye(3), np.array([1.5, -1.0, 0.0]))
    T = refine_point_to_plane(T_slid, m, n, data, (4.0, 2.0), 20, contour=ContourTerm(edges, refresh=2))
    assert np.linalg.norm(apply_transform(T, CENTRE) - CENTRE) < 0.4


def test_restarts_refreshing_their_pairs_are_scored_with_pairs_searched_at_their_end(scene):
    from ralpmr.register._cloud import ModelIndex
    from ralpmr.register._probes import point_losses, refit_point_to_plane

    pts, px, on_sphere, c_px, sil_r, edges = scene
    m, n = _sphere_model()
    data = pts[on_sphere]
    term = ContourTerm(edges, refresh=3)
    tree = ModelIndex(m, reach=3.0)
    starts = np.stack([make_transform(np.eye(3), np.array([dx, 0.0, 0.0])) for dx in (0.8, -0.6)])
    for iterations in (2, 4, 12):  # ending on a step that searched its pairs, and on ones that did not
        ends, _, losses = refit_point_to_plane(starts, tree, m, n, data, 2.0, iterations, contour=term)
        assert np.allclose(losses, point_losses(ends, tree, m, n, data, 2.0, term), atol=1e-12)
    assert np.linalg.norm(apply_transform(ends[0], CENTRE) - CENTRE) < 0.2
