"""Clean-up: depth threshold, grid support test, DBSCAN (checked against scikit-learn)."""

from __future__ import annotations

import numpy as np
import pytest

from ralpmr.stereo.cleanup import (
    dbscan_labels,
    dbscan_mask,
    depth_mask,
    grid_support_mask,
    lattice_dbscan_labels,
    lattice_radius,
    median_spacing_mm,
)


def _same_partition(a, b) -> bool:
    if not np.array_equal(a < 0, b < 0):
        return False
    pairs = {(x, y) for x, y in zip(a[a >= 0], b[b >= 0])}
    return len(pairs) == len({x for x, _ in pairs}) == len({y for _, y in pairs})


@pytest.mark.parametrize("seed", [0, 1])
def test_dbscan_labels_equal_scikit_learn(seed):
    from sklearn.cluster import DBSCAN

    rng = np.random.default_rng(seed)
    sheet = np.column_stack([rng.uniform(0, 30, (3000, 2)), rng.normal(60, 0.1, 3000)])
    blob = rng.normal([50, 50, 40], 0.5, (200, 3))
    noise = rng.uniform([0, 0, 20], [60, 60, 100], (150, 3))
    pts = np.vstack([sheet, blob, noise])
    ours = dbscan_labels(pts, 1.0, 6)
    ref = DBSCAN(eps=1.0, min_samples=6).fit_predict(pts)
    # Identical up to cluster numbering; border points touching two clusters may differ by the tie-break.
    core_ref = np.zeros(len(pts), bool)
    core_ref[DBSCAN(eps=1.0, min_samples=6).fit(pts).core_sample_indices_] = True
    assert _same_partition(ours[core_ref], ref[core_ref])
    assert np.array_equal(ours < 0, ref < 0)


def test_dbscan_mask_drops_noise_and_small_clusters():
    rng = np.random.default_rng(2)
    surface = np.column_stack([rng.uniform(0, 20, (4000, 2)), np.full(4000, 50.0)])
    stray = rng.normal([10, 10, 30], 0.2, (30, 3))  # a small dense cluster in front: a wrong match patch
    far = rng.uniform(0, 20, (20, 3)) + [0, 0, 100]
    pts = np.vstack([surface, stray, far])
    for backend in ("scipy", "sklearn"):
        keep, info = dbscan_mask(pts, 1.0, 6, 0.02, backend=backend)
        assert keep[:4000].all() and not keep[4000:].any()
        assert info["kept_clusters"] == 1 and info["clusters"] >= 2
    with pytest.raises(ValueError):
        dbscan_mask(pts, 1.0, 6, 0.02, backend="open3d")


def _grid_scene(seed):
    """A pinhole grid (step 5 px, f 1000 px) seeing a tilted plane, a near patch, a step and spikes, with holes."""
    rng = np.random.default_rng(seed)
    step, f = 5, 1000.0
    v, u = np.mgrid[0:80, 0:100] * step - [[[200]], [[250]]]
    z = 80.0 + 0.05 * u + rng.normal(0, 0.05, u.shape)
    z[10:30, 60:90] = 60.0  # a near patch (an instrument)
    z[50:, :30] += 6.0  # a depth step
    spikes = rng.random(u.shape) < 0.01
    z[spikes] += rng.uniform(5, 20, spikes.sum())
    z[rng.random(u.shape) < 0.05] = np.nan  # unmatched pixels
    grid = np.stack([u * z / f, v * z / f, z], axis=-1)
    return grid, step, f


@pytest.mark.parametrize("seed", [0, 1])
def test_lattice_dbscan_equals_the_kd_tree_dbscan(seed):
    grid, step, f = _grid_scene(seed)
    flat = grid.reshape(-1, 3)
    idx = np.flatnonzero(np.isfinite(flat[:, 2]))
    eps = 2.5 * median_spacing_mm(grid[..., 2], step, f)
    radius = lattice_radius(eps, step, f, float(flat[idx, 2].min()))
    assert radius == 4  # the near patch at 60 mm needs a wider window than the plane's 3
    ours = lattice_dbscan_labels(grid, eps, 6, radius)
    ref = dbscan_labels(flat[idx], eps, 6)
    assert np.all(ours[np.setdiff1d(np.arange(len(flat)), idx)] == -1)
    assert np.array_equal(ours[idx] < 0, ref < 0)
    assert _same_partition(ours[idx], ref)
    # Neighbours beyond the window are not seen: 3 x 3 cells cannot hold 12 samples.
    assert (dbscan_labels(flat[idx], eps, 12) >= 0).any() and (lattice_dbscan_labels(grid, eps, 12, 1) < 0).all()
    # dbscan_mask on the grid keeps what the k-d tree keeps, and falls back to it without a grid.
    keep_ref, info_ref = dbscan_mask(flat[idx], eps, 6, 0.02, "scipy")
    assert np.array_equal(
        dbscan_mask(flat[idx], eps, 6, 0.02, "lattice", grid=(idx, grid.shape[:2], radius))[0], keep_ref
    )
    assert np.array_equal(dbscan_mask(flat[idx], eps, 6, 0.02, "lattice")[0], keep_ref)


def test_depth_mask():
    pts = np.array([[0, 0, 50.0], [0, 0, 500.0], [0, 0, -3.0], [np.nan, 0, 40.0]])
    assert depth_mask(pts, 1.0, 250.0).tolist() == [True, False, False, False]


def test_grid_support_removes_spikes_keeps_edges():
    z = np.full((20, 20), 60.0)
    z[:, 10:] = 80.0  # a depth step: both sides are smooth surfaces
    z[5, 5] = 70.0  # an isolated mismatch
    z[15, 3] = np.nan
    keep = grid_support_mask(z, 1.0, 0.0, 3)
    assert not keep[5, 5] and not keep[15, 3]
    assert keep[:, 9].all() and keep[:, 10].all()  # both sides of the step survive
    assert keep[0, 0] and keep.sum() == 400 - 2


def test_median_spacing():
    z = np.full((4, 4), 100.0)
    assert median_spacing_mm(z, 5, 1000.0) == pytest.approx(0.5)


def test_lattice_dbscan_on_a_grid_narrower_than_its_window():
    grid, step, f = _grid_scene(0)
    strip = grid[:3, :4]  # 3 x 4 grid points, radius 4
    flat = strip.reshape(-1, 3)
    idx = np.flatnonzero(np.isfinite(flat[:, 2]))
    eps = 2.5 * median_spacing_mm(strip[..., 2], step, f)
    ours = lattice_dbscan_labels(strip, eps, 3, 4)
    assert _same_partition(ours[idx], dbscan_labels(flat[idx], eps, 3))
