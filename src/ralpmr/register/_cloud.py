"""Point-cloud helpers of the surface registration: voxel means, normals, neighbour grids, residuals."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..transforms import transform_scale


def voxel_downsample(points: np.ndarray, voxel: float, normals: np.ndarray | None = None, return_counts: bool = False):
    """Means of the points (and unit means of the normals) in each cubic voxel of side *voxel* mm.

    Returns ``points`` or ``(points, normals)``, with the per-voxel counts appended when *return_counts* (the
    weights that keep a least-squares fit to the means close to one on every point).
    """
    p = np.asarray(points, dtype=float)
    if voxel <= 0 or len(p) == 0:
        out, nrm, counts = p, normals, np.ones(len(p))
    else:
        q = np.floor((p - p.min(axis=0)) / voxel).astype(np.int64)
        dims = q.max(axis=0) + 1
        key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
        inv, counts = _voxel_index(key)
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


def _voxel_index(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(key, return_inverse=True, return_counts=True)[1:]`` in linear time (keys span a bounded range)."""
    size = int(key.max()) + 1
    if size > max(4 * len(key), 1 << 22):
        _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
        return inv.reshape(-1), counts
    full = np.bincount(key, minlength=size)
    rank = np.cumsum(full > 0) - 1
    return rank[key], full[full > 0]


def estimate_normals(points: np.ndarray, k: int = 12) -> np.ndarray:
    """PCA normals of the *k* nearest neighbours (Open3D), oriented away from the cloud's centroid."""
    import open3d as o3d

    p = np.asarray(points, dtype=float)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(min(k, len(p))))
    n = np.asarray(cloud.normals, dtype=float).copy()
    flip = np.einsum("ij,ij->i", n, p - p.mean(axis=0)) < 0
    n[flip] *= -1
    return n


def _in_grid(ijk: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """``np.all((ijk >= 0) & (ijk < dims), axis=1)`` for int64 indices, 3–4× faster (negatives as unsigned are huge)."""
    ok = ijk.view(np.uint64) < np.asarray(dims).astype(np.uint64)
    return ok[:, 0] & ok[:, 1] & ok[:, 2]


def _dilated_cells(points: np.ndarray, lo: np.ndarray, dims: np.ndarray, cell: float, r: int) -> np.ndarray:
    """The cells of a grid (corner *lo*, *dims* cells of side *cell*) within *r* cells of a point's, per axis."""
    grid = np.zeros(dims, dtype=bool)
    ijk = np.clip(np.floor((points - lo) / cell).astype(np.int64), 0, dims - 1)
    grid[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    return ndimage.maximum_filter(grid, size=2 * r + 1, mode="constant") if r > 0 else grid


def robust_extent(points: np.ndarray) -> float:
    """Length of the diagonal of the 5–95 % box of *points*."""
    lo, hi = np.percentile(points, [5, 95], axis=0)
    return float(np.linalg.norm(hi - lo))


class NeighbourGrid:
    """Approximate k-nearest neighbours from a lookup table on a regular grid (the objective asks hundreds of times).

    Each cell holds the *k* points nearest its centre (from a KD-tree, when a query first lands in it); a query
    returns them with exact distances, ``inf`` beyond *margin* of every point.  They are within a cell's
    half-diagonal of the true ones, which soft correspondences do not notice.
    """

    def __init__(self, points: np.ndarray, cell: float, k: int, margin: float):
        self.p = np.asarray(points, dtype=float)
        self.k = int(min(k, len(self.p)))
        self.cell = float(cell)
        self.lo = self.p.min(axis=0) - margin
        self.dims = np.maximum(np.ceil((self.p.max(axis=0) + margin - self.lo) / self.cell).astype(int), 1)
        # only cells within the margin of a point (a thin shell about the surface) get a table row
        reach = int(np.ceil(margin / self.cell))
        self.active = _dilated_cells(self.p, self.lo, self.dims, self.cell, reach).reshape(-1)
        # rows are filled on first use: a registration visits a few per cent of the shell
        self.tree = cKDTree(self.p)
        self.table = np.zeros((int(np.prod(self.dims)), self.k), dtype=np.int32)
        self.filled = np.zeros(len(self.table), dtype=bool)

    def _fill(self, flat: np.ndarray) -> None:
        missing = self.active[flat] & ~self.filled[flat]
        if not missing.any():
            return
        need = np.unique(flat[missing])
        cells = np.stack(np.unravel_index(need, tuple(self.dims)), axis=1)
        _, idx = self.tree.query(self.lo + (cells + 0.5) * self.cell, k=self.k)
        self.table[need] = np.asarray(idx, dtype=np.int32).reshape(-1, self.k)
        self.filled[need] = True

    def query(self, q: np.ndarray):
        """The *k* candidate neighbours of each query point and their distances (``inf`` when far)."""
        ijk = np.floor((q - self.lo) / self.cell).astype(np.int64)
        inside = _in_grid(ijk, self.dims)
        flat = np.where(inside, (ijk[:, 0] * self.dims[1] + ijk[:, 1]) * self.dims[2] + ijk[:, 2], 0)
        self._fill(flat)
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
    below_mm: float | None = None,
) -> np.ndarray:
    """Distance (mm) of each data point to the registered model surface.

    Point-to-plane to the nearest model point, or the plain distance more than 3 mm off the model's edge.  With
    *below_mm* only residuals under it are computed (the others ``inf``), by a search bounded by
    ``hypot(below_mm, 3)``: much faster when most of the data is far from the model.
    """
    s = transform_scale(T)
    R = T[:3, :3] / s
    q = ((np.asarray(data_points, dtype=float) - T[:3, 3]) @ R) / s
    tree = model_tree if model_tree is not None else cKDTree(model_points)
    res = np.full(len(q), np.inf)
    if below_mm is None:
        _, j = tree.query(q, k=1)
        near: slice | np.ndarray = slice(None)
    else:
        dist, j = tree.query(q, k=1, distance_upper_bound=float(np.hypot(below_mm, 3.0)) / s)
        near = np.flatnonzero(np.isfinite(dist))  # no arithmetic on the far ones (inf): most of a view
        q, j = q[near], j[near]
    delta = (q - model_points[j]) * s
    en = np.abs(np.einsum("ni,ni->n", delta, model_normals[j]))
    full = np.linalg.norm(delta, axis=1)
    side = np.sqrt(np.maximum(full**2 - en**2, 0.0))
    res[near] = np.where(side > 3.0, full, en)
    return res


class ModelIndex:
    """A KD-tree of the model points behind an exact "near the model" gate, about half the cost of the tree alone.

    A coarse occupancy grid of the model, dilated by *reach*, sends to the tree only the queries that can have a
    model point within the bound: the answers are ``cKDTree.query(q, k=1, distance_upper_bound=b ≤ reach)``'s.
    """

    def __init__(self, points: np.ndarray, reach: float, cell: float = 2.0):
        self.points = np.asarray(points, dtype=float)
        self.tree = cKDTree(self.points)
        self.reach = float(reach)
        self.cell = float(cell)
        self.lo = self.points.min(axis=0) - self.reach - self.cell
        self.dims = np.ceil((self.points.max(axis=0) + self.reach + self.cell - self.lo) / self.cell).astype(int) + 1
        # |q − p| < reach moves the cell index by at most floor(reach / cell) + 1 per axis
        r = int(np.floor(self.reach / self.cell)) + 1
        self.near = _dilated_cells(self.points, self.lo, self.dims, self.cell, r)

    def query(self, q: np.ndarray, k: int = 1, distance_upper_bound: float = np.inf):
        """As ``cKDTree.query(q, k=1, distance_upper_bound=b)`` for ``b ≤ reach``: distances, indices."""
        if k != 1 or not distance_upper_bound <= self.reach:
            return self.tree.query(q, k=k, distance_upper_bound=distance_upper_bound)
        q = np.asarray(q, dtype=float)
        ijk = np.floor((q - self.lo) / self.cell).astype(np.int64)
        inside = _in_grid(ijk, self.dims)
        ijk[~inside] = 0
        ask = np.flatnonzero(self.near[ijk[:, 0], ijk[:, 1], ijk[:, 2]] & inside)
        dist = np.full(len(q), np.inf)
        idx = np.full(len(q), len(self.points), dtype=np.intp)
        if len(ask):
            dist[ask], idx[ask] = self.tree.query(q[ask], k=1, distance_upper_bound=distance_upper_bound)
        return dist, idx


@dataclass(frozen=True)
class FitSurface:
    """A structure at the polish's resolution: points (LPS mm), outward normals, their :class:`ModelIndex`."""

    points: np.ndarray
    normals: np.ndarray
    index: ModelIndex

    def at(self, scale: float) -> tuple[np.ndarray, ModelIndex]:
        """The points times *scale* and their index (built anew at a scale other than 1: similarity fits only)."""
        if scale == 1.0:
            return self.points, self.index
        scaled = self.points * scale
        return scaled, ModelIndex(scaled, reach=self.index.reach)
