"""Mesh decimation to a triangle budget by vertex clustering, and the budget's shares.

:func:`cluster_decimate` keeps one *original* vertex per occupied grid cell, so per-vertex
attributes (uv, normals) carry over by indexing with the returned ``kept`` array; it is pure
numpy and fast enough for the capture path (``docs/scene.md``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["allocate_triangle_budget", "clean_mesh", "cluster_decimate", "unique_edges"]


def clean_mesh(
    vertices: np.ndarray, faces: np.ndarray, *, dedupe: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop index-degenerate faces, unreferenced vertices and (with *dedupe*, a sort) repeated faces.

    Returns ``(vertices (N', 3), faces (M', 3) int64 re-indexed, kept)``: ``kept`` is each
    returned vertex's input index, for carrying attributes over.
    """
    V = np.asarray(vertices)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n = len(V)
    if F.size:
        ok = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])
        F = F if ok.all() else F[ok]
    if dedupe and len(F):
        # Duplicates regardless of winding (a cluster collapse can produce both windings).
        first = _first_of_each_triple(F[:, 0], F[:, 1], F[:, 2], n)
        if len(first) != len(F):
            F = F[first]
    used = np.zeros(n, dtype=bool)
    used[F.ravel()] = True
    if used.all():  # every vertex used (a closed mesh): the same result without the gathers
        return V.copy(), F.copy(), np.arange(n, dtype=np.int64)
    kept = np.flatnonzero(used)
    remap = np.full(n, -1, dtype=np.int64)
    remap[kept] = np.arange(len(kept))
    return V[kept], remap[F], kept


def _first_of_each_triple(a: np.ndarray, b: np.ndarray, c: np.ndarray, n: int) -> np.ndarray:
    """Sorted indices of the first of each distinct vertex triple (any order) with indices below *n*."""
    # Column-wise ops: numpy reductions over a length-3 axis are slow.
    lo = np.minimum(np.minimum(a, b), c)
    hi = np.maximum(np.maximum(a, b), c)
    mid = a + b + c - lo - hi
    if n < (1 << 21):
        return np.sort(_first_of_each((lo * n + mid) * n + hi))
    _, first = np.unique(np.stack([lo, mid, hi], axis=1), axis=0, return_index=True)  # pragma: no cover
    return np.sort(first)  # pragma: no cover


def _first_of_each(key: np.ndarray) -> np.ndarray:
    """Index of the first occurrence of each distinct value of *key* (argsort beats np.unique here)."""
    order = np.argsort(key, kind="stable")
    sk = key[order]
    new = np.ones(len(sk), dtype=bool)
    new[1:] = sk[1:] != sk[:-1]
    return order[new]


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """Undirected edges of a triangle mesh, each once, as ``(E, 2)``."""
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(F) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    a = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    b = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    first = np.sort(_first_of_each(lo * (int(hi.max()) + 1) + hi))
    return np.stack([lo[first], hi[first]], axis=1)


def allocate_triangle_budget(counts: dict[str, int], budget: int) -> dict[str, int]:
    """Target triangles per mesh (*counts*: name -> triangles), in proportion to their sizes, summing to <= *budget*.

    When the total already fits, every mesh keeps its count.
    """
    total = int(sum(counts.values()))
    if total <= budget:
        return {k: int(v) for k, v in counts.items()}
    ratio = budget / total
    return {k: int(np.floor(v * ratio)) for k, v in counts.items()}


def _cluster_labels(V: np.ndarray, h: float, origin: np.ndarray) -> np.ndarray:
    """Cell label 0..K-1 of each vertex on a grid of cell size *h*."""
    q = np.floor((V - origin) / h).astype(np.int64)
    dims = q.max(axis=0) + 1
    key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    n_keys = int(dims[0] * dims[1] * dims[2])
    if n_keys <= 4 * len(V):
        # Dense lookup beats the sort in np.unique for the grids we use.
        occupied = np.zeros(n_keys, dtype=bool)
        occupied[key] = True
        rank = np.cumsum(occupied) - 1
        return rank[key]
    return np.unique(key, return_inverse=True)[1].reshape(-1)


def _collapsed_faces(labels: np.ndarray, F: np.ndarray, n_cells: int) -> np.ndarray:
    """Faces in cell space after clustering: non-degenerate, each cell triple once, input order."""
    L = labels[F]
    a, b, c = L[:, 0], L[:, 1], L[:, 2]
    ok = np.flatnonzero((a != b) & (b != c) & (a != c))
    return L[ok[_first_of_each_triple(a[ok], b[ok], c[ok], n_cells)]]


def _representatives(V: np.ndarray, labels: np.ndarray, n_cells: int) -> np.ndarray:
    """Per cell, the index of the vertex nearest the cell's mean."""
    counts = np.bincount(labels, minlength=n_cells).astype(float)
    means = np.empty((n_cells, 3))
    for k in range(3):
        means[:, k] = np.bincount(labels, weights=V[:, k], minlength=n_cells)
    means /= np.maximum(counts, 1)[:, None]
    diff = V - means[labels]
    d2 = diff[:, 0] ** 2 + diff[:, 1] ** 2 + diff[:, 2] ** 2
    # One sort on "cell + normalised distance" puts each cell's nearest vertex first.
    key = labels + 0.5 * d2 / (float(d2.max()) + 1e-300)
    order = np.argsort(key)
    ls = labels[order]
    first = np.concatenate([[True], ls[1:] != ls[:-1]])
    rep = np.empty(n_cells, dtype=np.int64)
    rep[ls[first]] = order[first]
    return rep


def cluster_decimate(
    vertices: np.ndarray, faces: np.ndarray, target_triangles: int, *, max_iter: int = 12
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decimate a triangle mesh to at most *target_triangles* by vertex clustering.

    The grid cell size is searched so that the result lands between 90 % and 100 % of the
    target; each occupied cell is represented by its input vertex nearest the cell mean, and
    face winding is preserved.

    Returns ``(vertices (N', 3), faces (M', 3) int64 with M' <= target, kept)``: the vertices are
    input ones, ``vertices_out == vertices[kept]``.  *max_iter* bounds the cell-size search.
    """
    V = np.asarray(vertices, dtype=float).reshape(-1, 3)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    target = max(int(target_triangles), 0)
    empty = V[:0], np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int64)
    if len(F) <= target:
        return clean_mesh(V, F)
    if target == 0 or len(V) == 0:
        return empty
    origin = V.min(axis=0)
    extent = float(np.max(V.max(axis=0) - origin))
    if not extent > 0:
        return empty
    best = _search_cell_size(V, F, target, origin, extent, max_iter)
    if best is None:
        # The search never got under the target (pathological meshes): one coarse cell grid.
        h = extent
        while best is None or len(best[2]) > target:
            labels = _cluster_labels(V, h, origin)
            n_cells = int(labels.max()) + 1
            best = (labels, n_cells, _collapsed_faces(labels, F, n_cells))
            h *= 2.0
    labels, n_cells, C = best
    return clean_mesh(V, _representatives(V, labels, n_cells)[C], dedupe=False)


def _search_cell_size(V: np.ndarray, F: np.ndarray, target: int, origin: np.ndarray, extent: float, max_iter: int):
    """The clustering with the most faces at most *target*: ``(labels, n_cells, collapsed faces)`` or None.

    Secant steps on ``faces ~ h^-alpha`` fitted to the last two tries, safeguarded by
    bisection; stops between 90 % and 100 % of the target.
    """
    sample = F[:: max(1, len(F) // 4000)]
    edge = np.sqrt(((V[sample[:, 0]] - V[sample[:, 1]]) ** 2).sum(axis=1))
    mean_edge = float(edge[edge > 0].mean()) if np.any(edge > 0) else extent / 100
    h = mean_edge * np.sqrt(len(F) / target) * 0.9  # faces ~ area / h^2
    lo_h, hi_h = 0.0, np.inf  # lo_h: too many faces; hi_h: fits
    best = None  # (labels, n_cells, collapsed faces)
    prev = None  # (log h, log n) of the previous try
    for _ in range(max_iter):
        labels = _cluster_labels(V, h, origin)
        n_cells = int(labels.max()) + 1
        C = _collapsed_faces(labels, F, n_cells)
        n = len(C)
        if n <= target:
            if best is None or n > len(best[2]):
                best = (labels, n_cells, C)
            hi_h = min(hi_h, h)
            if n >= 0.9 * target:
                break
        else:
            lo_h = max(lo_h, h)
        alpha = 2.0
        if prev is not None and n > 0 and abs(np.log(h) - prev[0]) > 1e-9:
            alpha = float(np.clip(-(np.log(n) - prev[1]) / (np.log(h) - prev[0]), 0.5, 4.0))
        prev = (np.log(h), np.log(max(n, 1)))
        step = h * (max(n, 1) / (0.95 * target)) ** (1.0 / alpha)
        if not (lo_h < step < hi_h):  # bisection, geometric once both ends are known
            if not np.isfinite(hi_h):
                step = 2.0 * h
            else:
                step = np.sqrt(lo_h * hi_h) if lo_h > 0 else 0.5 * (lo_h + hi_h)
        if np.isfinite(hi_h) and hi_h - lo_h < 1e-6 * hi_h:
            break
        h = step
    return best
