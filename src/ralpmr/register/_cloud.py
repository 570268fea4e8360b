"""Point-cloud helpers of the surface registration: voxel means, normals, neighbour grids, residuals."""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree


def voxel_downsample(points: np.ndarray, voxel: float, normals: np.ndarray | None = None, return_counts: bool = False):
    """Average the points (and normals) falling in each cubic voxel of side *voxel* mm.

    Evens out the density (stereo is denser near the camera) as well as reducing it.
    Returns ``points``, ``(points, normals)``, or either with the per-voxel point
    counts appended when *return_counts* (weights that keep a least-squares fit to
    the averages close to one on every point).
    """
    p = np.asarray(points, dtype=float)
    counts: np.ndarray
    nrm: np.ndarray | None
    if voxel <= 0 or len(p) == 0:
        out, nrm, counts = p, normals, np.ones(len(p))
    else:
        q = np.floor((p - p.min(axis=0)) / voxel).astype(np.int64)
        dims = q.max(axis=0) + 1
        key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
        _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        out = np.zeros((len(counts), 3))
        for a in range(3):
            out[:, a] = np.bincount(inv, weights=p[:, a]) / counts
        nrm = None
        if normals is not None:
            nrm = np.zeros((len(counts), 3))
            for a in range(3):
                nrm[:, a] = np.bincount(inv, weights=normals[:, a])
            nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    result: tuple = (out,) if normals is None else (out, nrm)
    if return_counts:
        result += (np.asarray(counts, dtype=float),)
    return result[0] if len(result) == 1 else result


def estimate_normals(points: np.ndarray, k: int = 12) -> np.ndarray:
    """PCA normals of a point cloud, oriented away from its centroid."""
    p = np.asarray(points, dtype=float)
    _, idx = cKDTree(p).query(p, k=min(k, len(p)), workers=-1)
    nb = p[idx] - p[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, :, 0]
    flip = np.einsum("ij,ij->i", n, p - p.mean(axis=0)) < 0
    n[flip] *= -1
    return n


def robust_extent(points: np.ndarray) -> float:
    lo, hi = np.percentile(points, [5, 95], axis=0)
    return float(np.linalg.norm(hi - lo))


def scale_of(T: np.ndarray) -> float:
    return float(np.cbrt(abs(np.linalg.det(T[:3, :3]))))


class NeighbourGrid:
    """Approximate k-nearest neighbours by a lookup table on a regular grid.

    Each cell stores the *k* points nearest its centre (found once with a KD-tree);
    a query returns those candidates with their exact distances.  The neighbours are
    within a cell's half-diagonal of the true ones, which soft correspondences over
    several neighbours do not notice, and a query costs one table lookup instead of a
    tree search — the registration evaluates its objective a few hundred times.
    Queries farther than *margin* from every point (give or take a cell) get distance ``inf``.
    """

    def __init__(self, points: np.ndarray, cell: float, k: int, margin: float):
        self.p = np.asarray(points, dtype=float)
        self.k = int(min(k, len(self.p)))
        self.cell = float(cell)
        self.lo = self.p.min(axis=0) - margin
        self.dims = np.maximum(np.ceil((self.p.max(axis=0) + margin - self.lo) / self.cell).astype(int), 1)
        # Only cells within the margin of a point need a table row: the points lie on a
        # surface, so that is a thin shell of the bounding box.
        occupied = np.zeros(self.dims, dtype=bool)
        ijk = np.clip(np.floor((self.p - self.lo) / self.cell).astype(np.int64), 0, self.dims - 1)
        occupied[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
        reach = int(np.ceil(margin / self.cell))
        self.active = ndimage.maximum_filter(occupied, size=2 * reach + 1, mode="constant") if reach > 0 else occupied
        cells = np.argwhere(self.active)
        centres = self.lo + (cells + 0.5) * self.cell
        _, idx = cKDTree(self.p).query(centres, k=self.k, workers=-1)
        self.table = np.zeros((int(np.prod(self.dims)), self.k), dtype=np.int32)
        flat = (cells[:, 0] * self.dims[1] + cells[:, 1]) * self.dims[2] + cells[:, 2]
        self.table[flat] = np.asarray(idx, dtype=np.int32).reshape(-1, self.k)
        self.active = self.active.reshape(-1)

    def query(self, q: np.ndarray):
        ijk = np.floor((q - self.lo) / self.cell).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < self.dims), axis=1)
        flat = np.where(inside, (ijk[:, 0] * self.dims[1] + ijk[:, 1]) * self.dims[2] + ijk[:, 2], 0)
        inside &= self.active[flat]
        idx = self.table[flat]
        diff = q[:, None, :] - self.p[idx]
        dist = np.sqrt(np.einsum("nki,nki->nk", diff, diff))
        dist[~inside] = np.inf
        return dist, idx


def surface_residuals(
    T: np.ndarray,
    model_points: np.ndarray,
    model_normals: np.ndarray,
    data_points: np.ndarray,
    model_tree: cKDTree | None = None,
) -> np.ndarray:
    """Distance (mm) of each data point to the registered model surface.

    Point-to-plane distance to the nearest model point's tangent plane, or the plain
    distance where the data point is off the model's edge (more than 3 mm sideways).
    """
    s = scale_of(T)
    R = T[:3, :3] / s
    q = ((np.asarray(data_points, dtype=float) - T[:3, 3]) @ R) / s
    tree = model_tree if model_tree is not None else cKDTree(model_points)
    _, j = tree.query(q, k=1)
    delta = (q - model_points[j]) * s
    en = np.abs(np.einsum("ni,ni->n", delta, model_normals[j]))
    full = np.linalg.norm(delta, axis=1)
    side = np.sqrt(np.maximum(full**2 - en**2, 0.0))
    return np.where(side > 3.0, full, en)
