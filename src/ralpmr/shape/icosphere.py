"""Icosahedral geodesic domes: near-uniform points on the unit sphere with their triangles.

A dome of frequency ``n`` splits every face of the icosahedron into ``n²``
triangles and projects the vertices onto the sphere (class I geodesic
subdivision); it has ``10 n² + 2`` vertices and ``20 n²`` faces.  Frequencies
1, 2, 4, 8 … nest (each dome contains the previous one's vertices), which is
the centre hierarchy of the RBF residual model.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np


def icosahedron() -> tuple[np.ndarray, np.ndarray]:
    """The 12 unit vertices and 20 outward-oriented faces of the regular icosahedron."""
    t = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [
            [-1, t, 0],
            [1, t, 0],
            [-1, -t, 0],
            [1, -t, 0],
            [0, -1, t],
            [0, 1, t],
            [0, -1, -t],
            [0, 1, -t],
            [t, 0, -1],
            [t, 0, 1],
            [-t, 0, -1],
            [-t, 0, 1],
        ],
        dtype=float,
    )
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    f = np.array(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ],
        dtype=np.int64,
    )
    return v, f


@lru_cache(maxsize=16)
def _dome(frequency: int) -> tuple[np.ndarray, np.ndarray]:
    v0, f0 = icosahedron()
    n = frequency
    ij = np.array([(i, j) for i in range(n + 1) for j in range(n + 1 - i)], dtype=float)
    local = {(int(i), int(j)): k for k, (i, j) in enumerate(ij)}
    tri_list = []
    for i in range(n):
        for j in range(n - i):
            tri_list.append((local[i, j], local[i + 1, j], local[i, j + 1]))
            if i + j < n - 1:
                tri_list.append((local[i + 1, j], local[i + 1, j + 1], local[i, j + 1]))
    tri = np.asarray(tri_list, dtype=np.int64)
    a, b, c = v0[f0[:, 0]], v0[f0[:, 1]], v0[f0[:, 2]]
    # points of every face: A + (B-A) i/n + (C-A) j/n  → (20, P, 3)
    pts = a[:, None, :] + (b - a)[:, None, :] * (ij[None, :, 0:1] / n) + (c - a)[:, None, :] * (ij[None, :, 1:2] / n)
    pts = pts.reshape(-1, 3)
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    key = np.round(pts * 1e9).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    # Keep vertex order stable: coarser-dome vertices first isn't needed, but sort by first appearance.
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    vertices = pts[first[order]]
    faces = (rank[inverse].reshape(20, -1)[:, tri.reshape(-1)]).reshape(-1, 3)
    # Outward orientation: the face normal must point away from the centre.
    p0, p1, p2 = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    flip = np.einsum("ij,ij->i", np.cross(p1 - p0, p2 - p0), p0 + p1 + p2) < 0
    faces[flip] = faces[flip][:, ::-1]
    vertices.setflags(write=False)
    faces.setflags(write=False)
    return vertices, faces


def geodesic_dome(frequency: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit-sphere vertices ``(10 n² + 2, 3)`` and outward faces ``(20 n², 3)`` of frequency *n*.

    Parameters
    ----------
    frequency
        Subdivisions per icosahedron edge (≥ 1).  Mean edge angle ≈ 1.1 / n rad.
    """
    n = int(frequency)
    if n < 1:
        raise ValueError(f"dome frequency must be ≥ 1, got {frequency}")
    v, f = _dome(n)
    return v.copy(), f.copy()


def dome_vertex_count(frequency: int) -> int:
    """``10 n² + 2``."""
    return 10 * int(frequency) ** 2 + 2


def frequency_for_points(n_points: int) -> int:
    """Smallest dome frequency with at least *n_points* vertices."""
    return max(1, int(np.ceil(np.sqrt(max(n_points - 2, 1) / 10.0))))


def mean_edge_angle(frequency: int) -> float:
    """Mean angle (rad) between neighbouring vertices of a dome of *frequency*."""
    v, f = _dome(int(frequency))
    e = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return float(np.mean(np.arccos(np.clip(np.einsum("ij,ij->i", v[e[:, 0]], v[e[:, 1]]), -1, 1))))
