"""Point-cloud clean-up: depth threshold, grid support test and DBSCAN clustering.

The paper thresholds depth to drop far, wrongly matched points and then keeps
DBSCAN's dense clusters.  Points here come from a regular pixel grid, so a cheap
local test on that grid (a point needs neighbours at a similar depth) first removes
isolated mismatches that DBSCAN would keep because they sit close to the surface.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..geometry import finite_rows


@dataclass
class CleanupParams:
    """Clean-up settings (mm unless noted).

    Attributes
    ----------
    min_depth_mm, max_depth_mm : keep points with ``min < z < max``
    support_mm : a grid neighbour *supports* a point when their depths differ by at
        most ``support_mm + support_rel·z``; points with fewer than ``min_support``
        supporting neighbours (of 8) are dropped (``None`` disables)
    support_rel : relative part of that tolerance
    min_support : supporting neighbours required
    dbscan_eps_mm : DBSCAN radius; ``None`` → ``dbscan_eps_factor`` × the median
        grid spacing in mm
    dbscan_eps_factor, dbscan_min_samples : DBSCAN settings
    min_cluster_fraction : clusters smaller than this fraction of all remaining
        points are dropped as strays
    dbscan_backend : ``"lattice"`` (:func:`lattice_dbscan_labels`, neighbours sought on the
        image grid), ``"scipy"`` (:func:`dbscan_labels`, a k-d tree) or ``"sklearn"``
    """

    min_depth_mm: float = 1.0
    max_depth_mm: float = 250.0
    support_mm: float | None = 1.0
    support_rel: float = 0.01
    min_support: int = 3
    dbscan_eps_mm: float | None = None
    dbscan_eps_factor: float = 2.5
    dbscan_min_samples: int = 6
    min_cluster_fraction: float = 0.02
    dbscan_backend: str = "lattice"

    def to_dict(self) -> dict:
        return asdict(self)


def depth_mask(points: np.ndarray, min_depth_mm: float, max_depth_mm: float) -> np.ndarray:
    """Points with finite coordinates and ``min_depth_mm < z < max_depth_mm``."""
    z = points[:, 2]
    return finite_rows(points) & (z > min_depth_mm) & (z < max_depth_mm)


def grid_support_mask(depth_grid: np.ndarray, tol_mm: float, rel: float, min_support: int) -> np.ndarray:
    """True where a grid depth is confirmed by at least *min_support* of its 8 grid neighbours.

    A neighbour confirms a point when their depths differ by at most
    ``tol_mm + rel·z``.  An isolated mismatch (a spike or a speckle of a few
    pixels) has no such neighbours, while points on a smooth surface, along its
    edges included, have three or more.

    Parameters
    ----------
    depth_grid : (rows, cols) z of the grid points, NaN where none
    tol_mm, rel : depth agreement tolerance
    min_support : required number of confirming neighbours (0–8)
    """
    rows, cols = depth_grid.shape
    pad = np.pad(depth_grid, 1, constant_values=np.nan)
    tol = tol_mm + rel * np.nan_to_num(depth_grid, nan=0.0)
    support = np.zeros((rows, cols), np.int8)
    with np.errstate(invalid="ignore"):
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dy or dx:
                    support += np.abs(pad[1 + dy : 1 + dy + rows, 1 + dx : 1 + dx + cols] - depth_grid) <= tol
    return np.isfinite(depth_grid) & (support >= min_support)


def median_spacing_mm(depth_grid: np.ndarray, step_px: float, focal_px: float) -> float:
    """Median distance (mm) between neighbouring grid points: ``step · z / f``."""
    z = depth_grid[np.isfinite(depth_grid)]
    if z.size == 0:
        return 1.0
    return float(step_px * np.median(z) / focal_px)


MAX_LATTICE_RADIUS = 4
"""Widest neighbour window (grid cells) :func:`dbscan_mask` searches on the grid; beyond it the k-d tree is used."""


def _labels_from_pairs(n: int, i: np.ndarray, j: np.ndarray, min_samples: int) -> np.ndarray:
    """DBSCAN labels (−1 = noise) of *n* points from their unordered pairs ``(i, j)`` within eps."""
    labels = np.full(n, -1, dtype=np.int64)
    core = np.bincount(i, minlength=n) + np.bincount(j, minlength=n) + 1 >= min_samples  # + itself
    cc = core[i] & core[j]
    _, comp = _components(n, i[cc], j[cc])
    core_ids = np.unique(comp[core])
    remap = np.full(n, -1, dtype=np.int64)
    remap[core_ids] = np.arange(len(core_ids))
    labels[core] = remap[comp[core]]
    # Border points: attach to a core neighbour (pairs are unordered, look both ways).
    for a, b in ((i, j), (j, i)):
        sel = core[a] & ~core[b]
        bb, aa = b[sel], a[sel]
        unset = labels[bb] < 0
        labels[bb[unset]] = labels[aa[unset]]
    return labels


def dbscan_labels(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """DBSCAN cluster labels (−1 = noise): scikit-learn's and Open3D's clustering, up to border tie-breaks.

    Core points have at least *min_samples* points (themselves included) within
    *eps*; clusters are the connected components of core points linked by
    distances ≤ *eps*; a non-core point within *eps* of a core point joins that
    core point's cluster.  Core points and noise are exactly scikit-learn's; a
    border point touching two clusters may join the other one, which can move a
    cluster across ``min_cluster_fraction`` (on the demo pair 3 of 32,083 points
    are kept differently, on the open-CAS liver pair 4 of 4,107).

    Kept by hand because the capture needs it (``python benchmarks/stereo.py --dbscan``,
    demo pair, 32k clean-up points, two runs at load 11-13): 48.7-75.0 ms CPU against
    81.3-82.4 ms for Open3D's ``cluster_dbscan`` (1.1-1.7x) and 227-240 ms for
    scikit-learn (3.2-4.7x); open-CAS liver pair 6.0-9.7 vs 7.9-10.5 vs 21.9-34.6 ms.
    Above all, neither import is paid: the capture path imports no Open3D or
    scikit-learn otherwise, and a fresh ``ralpmr capture`` / ``reconstruct`` process
    would pay 2.6 s for Open3D or 4.2 s more for scikit-learn (measured at load 13).
    Built on a ``scipy.spatial.cKDTree`` pair query and sparse connected components.
    """
    from scipy.spatial import cKDTree

    if len(points) == 0:
        return np.full(0, -1, dtype=np.int64)
    pairs = cKDTree(points).query_pairs(float(eps), output_type="ndarray")
    return _labels_from_pairs(len(points), pairs[:, 0], pairs[:, 1], min_samples)


def lattice_radius(eps_mm: float, step_px: float, focal_px: float, z_min_mm: float) -> int:
    """Grid cells a DBSCAN neighbour can be away: ``eps / (step · z_min / f)``, the spacing at the nearest point.

    Two points ``k`` grid cells apart are at least ``k · step · z / f`` apart at the
    nearer one's depth *z* (pinhole model; lens distortion and oblique rays at the
    image edges shrink this a little, so pairs just beyond the window are missed).
    """
    return max(1, int(np.ceil(eps_mm * focal_px / (step_px * max(z_min_mm, 1e-6)))))


def _components(n: int, i: np.ndarray, j: np.ndarray) -> tuple[int, np.ndarray]:
    """(count, component of each node) of *n* nodes linked by the edges ``(i, j)``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(i), np.int8), (i, j)), shape=(n, n))
    return connected_components(graph, directed=False)


def _window(rows: int, cols: int, radius: int):
    """``(a, b, reach)`` for each unordered offset ``(dy, dx)`` within *radius*: slices of the grid points that far
    apart, and ``reach = max(|dy|, |dx|)``."""
    for dy in range(radius + 1):
        for dx in range(-radius, radius + 1):
            if (dy or dx > 0) and dy < rows and abs(dx) < cols:
                a = (slice(0, rows - dy), slice(max(0, -dx), cols - max(0, dx)))
                b = (slice(dy, rows), slice(max(0, dx), cols - max(0, -dx)))
                yield a, b, max(dy, abs(dx))


def _join_core(core: np.ndarray, links: list) -> np.ndarray:
    """(rows, cols) cluster of each core point (−1 elsewhere) from the *links* of :func:`lattice_dbscan_labels`.

    The 8-neighbour links are joined first; a longer link only where it joins two of those components.
    """
    order = np.arange(core.size).reshape(core.shape)
    short = [(a, b, near & core[a] & core[b]) for a, b, reach, near in links if reach == 1]
    ends = [
        np.concatenate([order[s][m] for s, m in side])
        for side in ([(a, m) for a, _, m in short], [(b, m) for _, b, m in short])
    ]
    n_comp, comp = _components(core.size, *ends)
    comp = comp.reshape(core.shape)
    bridges = [
        (comp[a][m], comp[b][m])
        for a, b, reach, near in links
        if reach > 1
        for m in [near & core[a] & core[b] & (comp[a] != comp[b])]
    ]
    if bridges:
        comp = _components(n_comp, *(np.concatenate(side) for side in zip(*bridges)))[1][comp]
    return np.where(core, comp, -1)


def lattice_dbscan_labels(grid_points: np.ndarray, eps: float, min_samples: int, radius: int) -> np.ndarray:
    """DBSCAN labels (−1 = noise or no point) of points on an image grid, neighbours sought within *radius* cells.

    As :func:`dbscan_labels`, but the pairs within *eps* are found by comparing each
    grid point with the ``(2·radius + 1)² − 1`` grid points around it instead of a
    k-d tree: pairs farther apart on the grid are not seen (none are when *radius* is
    :func:`lattice_radius`, up to lens distortion).  Core points are joined along their
    links to the 8 grid neighbours first; a longer link is only used where it joins two
    of those components.  On the demo pair (32k points, radius 4) it keeps the same
    points as :func:`dbscan_labels` but one.

    Parameters
    ----------
    grid_points : (rows, cols, 3) points in grid order, NaN where the grid has none
    eps, min_samples : DBSCAN settings
    radius : neighbour window half-width in grid cells

    Returns
    -------
    (rows · cols,) int64 labels in ``grid_points.reshape(-1, 3)`` order
    """
    rows, cols, _ = grid_points.shape
    xyz = [np.ascontiguousarray(grid_points[..., k]) for k in range(3)]
    eps2, valid = float(eps) ** 2, np.isfinite(xyz[2])

    def near(a, b):
        d2 = (xyz[0][a] - xyz[0][b]) ** 2
        d2 += (xyz[1][a] - xyz[1][b]) ** 2
        d2 += (xyz[2][a] - xyz[2][b]) ** 2
        return d2 <= eps2  # False where either point is NaN

    links, count = [], valid.astype(np.int64)  # each point counts itself
    for a, b, reach in _window(rows, cols, radius):
        m = near(a, b)
        count[a] += m
        count[b] += m
        links.append((a, b, reach, m))
    core = valid & (count >= min_samples)
    labels = _join_core(core, links) if core.any() else np.full((rows, cols), -1, np.int64)
    # A border point joins the cluster of a core point within eps (the first found).
    by, bx = np.nonzero(valid & ~core & (count > 1))
    found = np.full(len(by), -1, np.int64)
    window = sorted(
        ((dy, dx) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)),
        key=lambda o: o[0] ** 2 + o[1] ** 2,
    )
    for dy, dx in window[1:]:  # the nearest first; (0, 0) is the point itself
        ny, nx = by + dy, bx + dx
        ok = (found < 0) & (ny >= 0) & (ny < rows) & (nx >= 0) & (nx < cols)
        ok[ok] = core[ny[ok], nx[ok]]
        ok[ok] = near((by[ok], bx[ok]), (ny[ok], nx[ok]))
        found[ok] = labels[ny[ok], nx[ok]]
    labels[by, bx] = found
    return labels.ravel()


def dbscan_mask(
    points: np.ndarray,
    eps_mm: float,
    min_samples: int,
    min_cluster_fraction: float,
    backend: str = "scipy",
    grid: tuple[np.ndarray, tuple[int, int], int] | None = None,
) -> tuple[np.ndarray, dict]:
    """Keep points in DBSCAN clusters holding at least *min_cluster_fraction* of the points.

    *backend* ``"scipy"`` uses :func:`dbscan_labels`, ``"sklearn"`` scikit-learn's DBSCAN,
    ``"lattice"`` :func:`lattice_dbscan_labels` on *grid* = (each point's flat grid index,
    grid (rows, cols), window radius), or :func:`dbscan_labels` without a grid or when the
    radius exceeds ``MAX_LATTICE_RADIUS``.  Returns the mask and ``{"clusters", "kept_clusters", "noise"}``.
    """
    n = len(points)
    if n == 0:
        return np.zeros(0, bool), {"clusters": 0, "kept_clusters": 0, "noise": 0}
    if backend == "sklearn":
        from sklearn.cluster import DBSCAN

        labels = DBSCAN(eps=float(eps_mm), min_samples=int(min_samples), algorithm="kd_tree", n_jobs=1).fit_predict(
            points
        )
    elif backend == "lattice" and grid is not None and grid[2] <= MAX_LATTICE_RADIUS:
        flat, (rows, cols), radius = grid
        grid_points = np.full((rows * cols, 3), np.nan)
        grid_points[flat] = points
        labels = lattice_dbscan_labels(grid_points.reshape(rows, cols, 3), eps_mm, min_samples, radius)[flat]
    elif backend in ("scipy", "lattice"):
        labels = dbscan_labels(points, eps_mm, min_samples)
    else:
        raise ValueError(f"backend must be 'scipy', 'lattice' or 'sklearn', got {backend!r}")
    good = labels >= 0
    ids, counts = np.unique(labels[good], return_counts=True)
    keep_ids = ids[counts >= max(min_samples, min_cluster_fraction * n)]
    mask = np.isin(labels, keep_ids)
    return mask, {"clusters": int(len(ids)), "kept_clusters": int(len(keep_ids)), "noise": int((~good).sum())}
