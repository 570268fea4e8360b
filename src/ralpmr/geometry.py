"""Triangle-mesh basics shared by every stage (plain ``(N, 3)`` vertex and ``(M, 3)`` face arrays)."""

from __future__ import annotations

import numpy as np


def finite_rows(points: np.ndarray) -> np.ndarray:
    """``(N,)`` True where every coordinate of an ``(N, 3)`` array is finite.

    Column by column: ``np.isfinite(points).all(axis=1)`` gives the same booleans ~10x slower
    (an axis-1 reduction over 3 columns), and the capture calls this on every stereo point.
    """
    return np.isfinite(points[:, 0]) & np.isfinite(points[:, 1]) & np.isfinite(points[:, 2])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals; outward for a consistently wound closed mesh.

    Vertices on no (non-degenerate) face get ``(0, 0, 1)``.
    """
    V = np.asarray(vertices, dtype=float)
    F = np.asarray(faces, dtype=np.int64)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    idx = F.reshape(-1)
    # bincount is ~10x faster than np.add.at for the scatter-add
    summed = np.stack([np.bincount(idx, weights=np.repeat(fn[:, k], 3), minlength=len(V)) for k in range(3)], axis=1)
    return unit_rows(summed)


def unit_rows(vectors: np.ndarray) -> np.ndarray:
    """Each row of *vectors* ``(N, 3)`` scaled to unit length; ``(0, 0, 1)`` where it has none."""
    n = np.asarray(vectors, dtype=float)
    length = np.linalg.norm(n, axis=1)
    bad = ~(length > 1e-12)
    n = n / np.where(bad, 1.0, length)[:, None]
    n[bad] = (0.0, 0.0, 1.0)
    return n


def mesh_centroid(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Centroid of the volume a closed mesh encloses (signed tetrahedra); the vertex mean if it is open."""
    V = np.asarray(vertices, dtype=float)
    F = np.asarray(faces, dtype=np.int64)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    vol6 = np.einsum("ij,ij->i", a, np.cross(b, c))
    total = vol6.sum()
    if abs(total) < 1e-9:
        return V.mean(axis=0)
    return ((a + b + c) * vol6[:, None]).sum(axis=0) / (4.0 * total)


def raycasting_scene(vertices: np.ndarray, faces: np.ndarray):
    """An Open3D ``RaycastingScene`` holding one triangle mesh (float32 vertices, uint32 faces)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d_tensor(np.asarray(vertices, np.float32)), o3d_tensor(np.asarray(faces, np.uint32)))
    return scene


def o3d_tensor(array: np.ndarray):
    """An Open3D tensor of a numpy array (Open3D's type stubs don't declare the numpy constructor)."""
    import open3d as o3d

    return o3d.core.Tensor(array)  # type: ignore[call-overload]
