"""Distances that matter for nerve sparing: each tumour to the prostate capsule and to each NVB.

All in patient LPS mm, computed once at pre-op time and stored in ``preop.json``
under ``measurements`` (the viewer only draws them)::

    "measurements": [
        {"name": "tumor_1 → capsule", "from": "tumor_1", "to": "prostate", "kind": "capsule",
         "distance_mm": 3.4, "from_point_mri": [x, y, z], "to_point_mri": [x, y, z]},
        {"name": "tumor_1 → nvb_left", "from": "tumor_1", "to": "nvb_left", "kind": "nvb", ...},
    ]

The tumour lies inside the gland, so its distance to the capsule is the smallest
distance from the tumour's surface to the prostate's surface (0 where it
breaches the capsule: extraprostatic extension).  Tumour → NVB is the smallest
distance between the two surfaces, found from both sides (vertices of one to the
triangles of the other), so a coarse mesh on one side cannot hide the gap.
"""

from __future__ import annotations

import numpy as np

from ..geometry import o3d_tensor, raycasting_scene
from ..organs import is_tumor

__all__ = ["closest_points_on_mesh", "surface_gap", "nerve_sparing_measurements"]

#: Organs the tumours are measured to, and the kind each measurement is.
_TARGETS = (("prostate", "capsule"), ("nvb_left", "nvb"), ("nvb_right", "nvb"))


def closest_points_on_mesh(points, vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Closest point on the triangle mesh for each of *points* ``(N, 3)``.

    Returns
    -------
    closest : (N, 3) array
        The closest surface point of each point.
    distance : (N,) array
        Their distances (mm, unsigned).
    """

    P = np.asarray(points, dtype=float).reshape(-1, 3)
    scene = raycasting_scene(vertices, faces)
    closest = scene.compute_closest_points(o3d_tensor(P.astype(np.float32)))["points"].numpy().astype(float)
    return closest, np.linalg.norm(closest - P, axis=1)


def surface_gap(mesh_a, mesh_b) -> tuple[float, np.ndarray, np.ndarray]:
    """Smallest distance between two triangle meshes, and where it is.

    Parameters
    ----------
    mesh_a, mesh_b : tuple
        ``(vertices (N, 3), faces (M, 3))`` in the same frame (mm).

    Returns
    -------
    distance : float
        The smallest gap (mm), searched from the vertices of each mesh to the
        triangles of the other.
    point_a, point_b : (3,) arrays
        The end points of that gap, on *mesh_a* and on *mesh_b*.
    """
    (Va, Fa), (Vb, Fb) = mesh_a, mesh_b
    Va, Vb = np.asarray(Va, float), np.asarray(Vb, float)
    on_b, d_ab = closest_points_on_mesh(Va, Vb, Fb)
    on_a, d_ba = closest_points_on_mesh(Vb, Va, Fa)
    i, j = int(np.argmin(d_ab)), int(np.argmin(d_ba))
    if d_ab[i] <= d_ba[j]:
        return float(d_ab[i]), Va[i].copy(), on_b[i]
    return float(d_ba[j]), on_a[j], Vb[j].copy()


def nerve_sparing_measurements(meshes: dict) -> list[dict]:
    """Tumour → capsule and tumour → NVB shortest distances for every tumour in *meshes*.

    Parameters
    ----------
    meshes : dict
        ``organ -> (vertices, faces)`` in patient LPS mm (the pre-op models).

    Returns
    -------
    list of dict
        One entry per (tumour, target) pair present, in the order tumour 1, 2, …
        then capsule, left NVB, right NVB; keys ``name``, ``from``, ``to``,
        ``kind`` (``"capsule"`` or ``"nvb"``), ``distance_mm``,
        ``from_point_mri``, ``to_point_mri``.
    """
    tumours = sorted((k for k in meshes if is_tumor(k)), key=lambda k: int(k.split("_")[-1]))
    out = []
    for tumour in tumours:
        for target, kind in _TARGETS:
            if target not in meshes:
                continue
            d, p_from, p_to = surface_gap(meshes[tumour], meshes[target])
            out.append(
                {
                    "name": f"{tumour} → {'capsule' if kind == 'capsule' else target}",
                    "from": tumour,
                    "to": target,
                    "kind": kind,
                    "distance_mm": round(d, 2),
                    "from_point_mri": [round(float(v), 3) for v in p_from],
                    "to_point_mri": [round(float(v), 3) for v in p_to],
                }
            )
    return out
