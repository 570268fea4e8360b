"""Mesh decimation to a triangle budget.

Two methods:

- :func:`cluster_decimate` (default): vertex clustering on a uniform grid where
  each occupied cell is represented by one of its *original* vertices (the one
  nearest the cell mean).  Because the kept vertices are original ones, any
  per-vertex attribute (texture coordinates, normals, colours) carries over by
  indexing with the returned ``kept`` array.  It is pure numpy and fast
  (a few ms for 10^5 triangles), which the 1.5 s capture budget needs.
- :func:`quadric_decimate`: Open3D's quadric error decimation; better shapes at
  strong reductions but ~10x slower and it moves vertices (so attributes are
  dropped).  Used for the pre-op planning scene where time doesn't matter.

:func:`allocate_triangle_budget` shares a budget between meshes in proportion
to their size, like the paper's fixed 125k-polygon scene budget.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "allocate_triangle_budget",
    "clean_mesh",
    "cluster_decimate",
    "quadric_decimate",
    "decimate_mesh",
]


def clean_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop index-degenerate and duplicate faces and unreferenced vertices.

    Parameters
    ----------
    vertices : (N, 3) array
    faces : (M, 3) integer array

    Returns
    -------
    vertices : (N', 3) array
    faces : (M', 3) int64 array, re-indexed into the returned vertices
    kept : (N',) int64 array
        Index of each returned vertex in the input, for carrying attributes over.
    """
    V = np.asarray(vertices)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n = len(V)
    if F.size:
        ok = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])
        F = F[ok]
    if len(F):
        # Duplicates regardless of winding (a cluster collapse can produce both windings).
        lo, hi = F.min(axis=1), F.max(axis=1)
        mid = F.sum(axis=1) - lo - hi
        if n < (1 << 21):
            first = _first_of_each(((lo * n + mid) * n + hi))
        else:
            _, first = np.unique(np.stack([lo, mid, hi], axis=1), axis=0, return_index=True)
        if len(first) != len(F):
            F = F[np.sort(first)]
    used = np.zeros(n, dtype=bool)
    used[F.ravel()] = True
    kept = np.flatnonzero(used)
    remap = np.full(n, -1, dtype=np.int64)
    remap[kept] = np.arange(len(kept))
    return V[kept], remap[F], kept


def _first_of_each(key: np.ndarray) -> np.ndarray:
    """Index of the first occurrence of each distinct value of *key* (argsort beats np.unique here)."""
    order = np.argsort(key, kind="stable")
    sk = key[order]
    new = np.ones(len(sk), dtype=bool)
    new[1:] = sk[1:] != sk[:-1]
    return order[new]


def allocate_triangle_budget(counts: dict[str, int], budget: int) -> dict[str, int]:
    """Share *budget* triangles between meshes in proportion to their sizes.

    Parameters
    ----------
    counts
        Triangle count per mesh name.
    budget
        Total number of triangles allowed.

    Returns
    -------
    dict
        Target triangle count per mesh; equal to the input count for every mesh
        when the total already fits.  The targets sum to at most *budget*.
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
    order = np.argsort(key)
    sk = key[order]
    new = np.ones(len(sk), dtype=np.int64)
    new[0] = 0
    new[1:] = sk[1:] != sk[:-1]
    labels = np.empty(len(key), dtype=np.int64)
    labels[order] = np.cumsum(new)
    return labels


def _surviving_faces(labels: np.ndarray, F: np.ndarray) -> int:
    L = labels[F]
    return int(np.count_nonzero((L[:, 0] != L[:, 1]) & (L[:, 1] != L[:, 2]) & (L[:, 0] != L[:, 2])))


def cluster_decimate(
    vertices: np.ndarray, faces: np.ndarray, target_triangles: int, *, max_iter: int = 16
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decimate a triangle mesh to at most *target_triangles* by vertex clustering.

    The grid cell size is searched (secant steps on the ~1/h^2 law of surface
    meshes, safeguarded by bisection) so the result lands just under the target.
    Face winding is preserved.

    Parameters
    ----------
    vertices : (N, 3) array
    faces : (M, 3) integer array
    target_triangles : int
        Upper bound on the number of faces returned (>= 0).
    max_iter : int
        Cell-size search steps.

    Returns
    -------
    vertices : (N', 3) array
        A subset of the input vertices.
    faces : (M', 3) int64 array with ``M' <= target_triangles``
    kept : (N',) int64 array
        Input index of each returned vertex (``vertices_out == vertices[kept]``).
    """
    V = np.asarray(vertices, dtype=float).reshape(-1, 3)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    target = max(int(target_triangles), 0)
    if len(F) <= target:
        return clean_mesh(V, F)
    if target == 0 or len(V) == 0:
        return V[:0], np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int64)

    origin = V.min(axis=0)
    extent = float(np.max(V.max(axis=0) - origin))
    if extent <= 0:
        return V[:0], np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int64)
    edge = np.linalg.norm(V[F[:, 0]] - V[F[:, 1]], axis=1)
    mean_edge = float(np.mean(edge[edge > 0])) if np.any(edge > 0) else extent / 100
    # Surface meshes: faces ~ area / h^2, so h ~ edge * sqrt(M / target).
    h = mean_edge * np.sqrt(len(F) / target) * 0.9
    lo, hi = 0.0, np.inf  # lo: too many faces; hi: fits
    best_h, best_labels = None, None
    lower_ok = 0.85 * target
    for _ in range(max_iter):
        labels = _cluster_labels(V, h, origin)
        n = _surviving_faces(labels, F)
        if n <= target:
            if best_h is None or h < best_h:
                best_h, best_labels = h, labels
            hi = min(hi, h)
            if n >= lower_ok:
                break
        else:
            lo = max(lo, h)
        step = h * np.sqrt(max(n, 1) / target) * (1.01 if n > target else 0.99)
        if not (lo < step < hi):
            step = (lo + hi) / 2 if np.isfinite(hi) else 2 * h
        if np.isfinite(hi) and hi - lo < 1e-4 * hi:
            break
        h = step
    if best_labels is None:
        # Degenerate search (shouldn't happen): collapse everything into one cell per extent.
        best_labels = _cluster_labels(V, extent * 1.01 + 1e-9, origin)

    labels = best_labels
    n_cells = int(labels.max()) + 1
    counts = np.bincount(labels, minlength=n_cells).astype(float)
    means = np.stack([np.bincount(labels, weights=V[:, k], minlength=n_cells) for k in range(3)], axis=1)
    means /= np.maximum(counts, 1)[:, None]
    d2 = np.sum((V - means[labels]) ** 2, axis=1)
    order = np.lexsort((d2, labels))  # by cell, nearest to the mean first
    first_in_cell = np.ones(len(order), dtype=bool)
    first_in_cell[1:] = labels[order][1:] != labels[order][:-1]
    rep = np.empty(n_cells, dtype=np.int64)
    rep[labels[order][first_in_cell]] = order[first_in_cell]
    F_new = rep[labels[F]]
    V_out, F_out, kept_local = clean_mesh(V, F_new)
    return V_out, F_out, kept_local


def quadric_decimate(vertices: np.ndarray, faces: np.ndarray, target_triangles: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric error decimation (Open3D) to at most *target_triangles*.

    Falls back to :func:`cluster_decimate` when Open3D is unavailable or
    overshoots the target.

    Returns
    -------
    vertices : (N', 3) float64 array
    faces : (M', 3) int64 array
    """
    V = np.asarray(vertices, dtype=float).reshape(-1, 3)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    target = max(int(target_triangles), 0)
    if len(F) <= target:
        V2, F2, _ = clean_mesh(V, F)
        return V2, F2
    try:
        import open3d as o3d
    except ImportError:  # pragma: no cover - open3d is a dependency
        V2, F2, _ = cluster_decimate(V, F, target)
        return V2, F2
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F.astype(np.int32)))
    out = mesh.simplify_quadric_decimation(target_number_of_triangles=target)
    V2 = np.asarray(out.vertices, dtype=float)
    F2 = np.asarray(out.triangles, dtype=np.int64)
    V2, F2, _ = clean_mesh(V2, F2)
    if len(F2) > target or len(F2) == 0:
        V2, F2, _ = cluster_decimate(V, F, target)
    return V2, F2


def decimate_mesh(
    vertices: np.ndarray, faces: np.ndarray, target_triangles: int, *, method: str = "cluster"
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Decimate with *method* ``"cluster"`` or ``"quadric"``.

    Returns ``(vertices, faces, kept)`` where *kept* maps output vertices to
    input ones for ``"cluster"`` and is ``None`` for ``"quadric"`` (vertices move).
    """
    if method == "cluster":
        return cluster_decimate(vertices, faces, target_triangles)
    if method == "quadric":
        V, F = quadric_decimate(vertices, faces, target_triangles)
        return V, F, None
    raise ValueError(f"unknown decimation method {method!r} (use 'cluster' or 'quadric')")
