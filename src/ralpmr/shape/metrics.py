"""Distances between points and triangle meshes (fit errors, surface comparisons)."""

from __future__ import annotations

import numpy as np

from ..geometry import o3d_tensor, raycasting_scene


def point_to_mesh_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unsigned distance (mm) from each point ``(N, 3)`` to the closest point of the triangle mesh."""
    d = raycasting_scene(vertices, faces).compute_distance(o3d_tensor(np.asarray(points, np.float32)))
    return d.numpy().astype(float)


def error_summary(d: np.ndarray) -> dict[str, float]:
    """``{"mean", "p95", "max"}`` of distances (mm)."""
    d = np.asarray(d, float)
    if d.size == 0:
        return {"mean": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"mean": float(np.mean(d)), "p95": float(np.percentile(d, 95)), "max": float(np.max(d))}


def sample_mesh(vertices: np.ndarray, faces: np.ndarray, n_points: int, seed: int = 0) -> np.ndarray:
    """Area-uniform random points on a triangle mesh."""
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(seed)
    k = rng.choice(len(f), n_points, p=area / area.sum())
    r1, r2 = rng.random(n_points), rng.random(n_points)
    s = np.sqrt(r1)
    return (1 - s)[:, None] * a[k] + (s * (1 - r2))[:, None] * b[k] + (s * r2)[:, None] * c[k]


def symmetric_surface_distance(
    vertices, faces, reference_points, n_samples: int = 20000, seed: int = 0
) -> dict[str, float]:
    """Mean symmetric distance between a mesh and a densely sampled reference surface.

    ``mesh → reference`` uses random points of the mesh and their nearest reference
    sample; ``reference → mesh`` the exact point-to-triangle distance.  Returns
    ``{"mean", "mesh_to_ref", "ref_to_mesh", "p95", "max"}`` in mm.
    """
    from scipy.spatial import cKDTree

    ref = np.asarray(reference_points, float)
    d_ref = point_to_mesh_distance(ref, vertices, faces)
    samples = sample_mesh(vertices, faces, n_samples, seed)
    d_mesh, _ = cKDTree(ref).query(samples)
    both = np.concatenate([d_ref, d_mesh])
    return {
        "mean": float(0.5 * (d_ref.mean() + d_mesh.mean())),
        "mesh_to_ref": float(d_mesh.mean()),
        "ref_to_mesh": float(d_ref.mean()),
        "p95": float(np.percentile(both, 95)),
        "max": float(both.max()),
    }
