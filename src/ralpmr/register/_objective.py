"""The fuzzy (proximity + coverage) objective of one resolution level, with its Jacobian."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..transforms import apply_transform, transform_scale
from ._cloud import NeighbourGrid
from ._step import skew
from .options import ObjectiveOptions, RegistrationOptions


def _point_jacobian(x: np.ndarray, pivot: np.ndarray, similarity: bool) -> np.ndarray:
    """d x' / d params of x' = exp(s) R(ω)(x − c) + c + t at 0, for (N, 3) camera points → (N, 3, 6|7)."""
    v = x - pivot
    J = np.zeros((len(x), 3, 7 if similarity else 6))
    J[:, :, :3] = -skew(v)
    J[:, 0, 3] = J[:, 1, 4] = J[:, 2, 5] = 1.0
    if similarity:
        J[:, :, 6] = v
    return J


def _soft_weights(dist: np.ndarray, sig2: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian weights of each query's candidates (rows sum to 1), and the queries with none near."""
    far = ~np.isfinite(dist[:, 0])
    dist[far] = 0.0
    w = np.exp(-(dist**2 - dist.min(axis=1, keepdims=True) ** 2) / (2 * sig2))
    w /= w.sum(axis=1, keepdims=True)
    return w, far


class Footprint:
    """Where the data is seen in the image: an occupancy grid over (x/z, y/z), and its depth.

    Coverage asks for data only where data could have been seen; :meth:`weight` fades from 0 at
    the edge to 1 two cells inside, so that the objective stays continuous.
    """

    def __init__(self, data_points: np.ndarray, cell_mm: float, min_count: int = 2, fade_cells: float = 2.0):
        d = data_points[data_points[:, 2] > 0]
        z = float(np.median(d[:, 2]))
        self.cell = cell_mm / max(z, 1e-6)
        uv = d[:, :2] / d[:, 2:3]
        self.origin = uv.min(axis=0) - 3 * self.cell
        ij = np.floor((uv - self.origin) / self.cell).astype(int)
        shape = ij.max(axis=0) + 4
        counts = np.zeros(shape, dtype=int)
        np.add.at(counts, (ij[:, 0], ij[:, 1]), 1)
        occ = counts >= min_count
        occ = ndimage.binary_closing(occ, iterations=1)
        self.grid = ndimage.binary_fill_holes(occ)
        self.soft = np.clip(ndimage.distance_transform_edt(self.grid) / fade_cells, 0.0, 1.0)
        # Depth seen in each cell (median), holes filled from the nearest seen cell.
        key = ij[:, 0] * shape[1] + ij[:, 1]
        order = np.lexsort((d[:, 2], key))
        ks, zs = key[order], d[order, 2]
        first = np.r_[0, np.flatnonzero(np.diff(ks)) + 1]
        last = np.r_[first[1:], len(ks)]
        depth = np.full(shape, np.nan)
        depth.reshape(-1)[ks[first]] = zs[(first + last - 1) // 2]
        _, (ii, jj) = ndimage.distance_transform_edt(~np.isfinite(depth), return_indices=True)
        self.depth = depth[ii, jj]

    def _cells(self, points_cam: np.ndarray):
        z = points_cam[:, 2]
        ok = z > 0
        uv = np.full((len(points_cam), 2), -1e9)
        uv[ok] = points_cam[ok, :2] / z[ok, None]
        return (uv - self.origin) / self.cell - 0.5

    def weight(self, points_cam: np.ndarray) -> np.ndarray:
        """Soft membership in [0, 1] (bilinear in the faded grid)."""
        c = self._cells(points_cam)
        return ndimage.map_coordinates(self.soft, c.T, order=1, mode="constant", cval=0.0)

    def depth_at(self, points_cam: np.ndarray) -> np.ndarray:
        """Depth of the observed surface along each point's line of sight (bilinear)."""
        c = self._cells(points_cam)
        return ndimage.map_coordinates(self.depth, c.T, order=1, mode="nearest")


@dataclass(frozen=True)
class ObjectiveTerms:
    """One evaluation of a level's objective: the cost and what the residuals are built from."""

    cost: float
    pivot: np.ndarray
    scale: float
    prox: tuple
    cov: tuple


class Level:
    """One resolution level (*voxel*, *sigma*) of the fuzzy objective: subsampled clouds, their neighbour grids.

    The visible model weight that normalises coverage (``n_vis0``, :meth:`visible_weight` at a reference pose, so
    that costs compare across starts) is an argument of :meth:`terms`: an evaluation changes no state.
    """

    def __init__(
        self,
        model,
        normals,
        data,
        footprint: Footprint,
        voxel: float,
        sigma: float,
        opts: RegistrationOptions,
        similarity: bool,
    ):
        sch = opts.schedule
        cell_mm = max(sch.grid_cell_mm, voxel)
        self.m, self.n, self.d = model, normals, data
        self.mn = np.hstack([np.asarray(model, dtype=float), np.asarray(normals, dtype=float)])
        self.mgrid = NeighbourGrid(model, cell_mm, sch.n_neighbours, 3.0 * sigma)
        self.dgrid = NeighbourGrid(data, cell_mm, max(3, sch.n_neighbours // 2), 3.0 * sigma)
        self.footprint = footprint
        self.sigma = float(sigma)
        self.objective: ObjectiveOptions = opts.objective
        self.similarity = similarity
        self.occlusion_mm = float(max(float(sigma), opts.inlier_threshold_mm))

    def visibility(self, y: np.ndarray, ny: np.ndarray) -> np.ndarray:
        """Soft visibility in [0, 1]: facing the camera (fading in over 0.25 in cosine) × in the footprint."""
        dist = np.linalg.norm(y, axis=1)
        cos = -np.einsum("ij,ij->i", ny, y) / np.maximum(dist, 1e-12)
        v = np.clip((cos - self.objective.facing_min_cos) / 0.25, 0.0, 1.0)  # facing
        m = v > 0
        v[m] *= self.footprint.weight(y[m])
        # Occlusion: a model point behind the observed surface (other tissue in front of
        # it) cannot be seen, so it is neither covered nor uncovered.  A point in front
        # of the observed surface keeps its weight and, having no data near it, costs.
        m = v > 0
        ahead = self.footprint.depth_at(y[m]) - y[m, 2]
        v[m] *= np.clip((ahead + 2.0 * self.occlusion_mm) / self.occlusion_mm, 0.0, 1.0)
        return v

    def _visible(self, T: np.ndarray):
        """Model points and normals in the camera frame at *T*, and their visibility weights."""
        s = transform_scale(T)
        R = T[:3, :3] / s
        y = self.m @ (s * R).T + T[:3, 3]
        ny = self.n @ R.T
        return y, ny, self.visibility(y, ny)

    def visible_weight(self, T: np.ndarray) -> float:
        """The visible model weight at *T* (at least 1): the coverage normaliser ``n_vis0``."""
        v_all = self._visible(T)[2]
        return max(float(v_all[v_all > 0].sum()), 1.0)

    def _proximity(self, T: np.ndarray):
        """Data → model: soft point-to-plane, looked up in the model frame (fixed grid)."""
        s = transform_scale(T)
        R = T[:3, :3] / s
        t = T[:3, 3]
        sig2 = self.sigma**2
        q = ((self.d - t) @ R) / s
        dist, idx = self.mgrid.query(q)
        a, far_p = _soft_weights(dist * s, sig2)
        # one gather of points and normals together (the same sums as two)
        mean_mn = np.einsum("nk,nkj->nj", a, self.mn[idx])
        ybar = mean_mn[:, :3] @ (s * R).T + t
        nbar = mean_mn[:, 3:] @ R.T
        nbar /= np.maximum(np.linalg.norm(nbar, axis=1, keepdims=True), 1e-12)
        delta = self.d - ybar
        en = np.einsum("ni,ni->n", nbar, delta)
        et = delta - en[:, None] * nbar
        eps2 = en**2 + self.objective.tangential_weight * np.einsum("ni,ni->n", et, et)
        # Asymmetric kernel: a data point in front of the model surface may be tissue occluding the gland, so it stops
        # counting sooner (width κσ) than a point behind the surface, where the model itself would hide it (width σ).
        kappa2 = np.where(en > 0, self.objective.occluder_kernel_ratio**2, 1.0)
        wp = np.exp(-eps2 / (2 * sig2 * kappa2))
        wp[far_p] = 0.0
        cost_p = sig2 * np.sum(1.0 - wp) / len(self.d)
        return cost_p, (ybar, nbar, delta, wp, kappa2)

    def _coverage(self, T: np.ndarray, n_vis0: float):
        """Visible model → data: soft point-to-plane with a tangential part."""
        sig2 = self.sigma**2
        y, ny, v_all = self._visible(T)
        vis = v_all > 0
        v = v_all[vis]
        yv = y[vis]
        lam_c = self.objective.coverage_tangential_weight
        if len(yv):
            dc, jc = self.dgrid.query(yv)
            b, far_c = _soft_weights(dc, sig2)
            dbar = np.einsum("nk,nki->ni", b, self.d[jc])
            deltac = yv - dbar
            nv = ny[vis]
            ecn = np.einsum("ni,ni->n", nv, deltac)
            ec2 = ecn**2 + lam_c * (np.einsum("ni,ni->n", deltac, deltac) - ecn**2)
            wc = np.exp(-ec2 / (2 * sig2))
            wc[far_c] = 0.0
        else:
            deltac, nv = np.zeros((0, 3)), np.zeros((0, 3))
            wc = np.zeros(0)
        # Visibility lost since the start of the level counts as uncovered, so that the
        # objective does not reward turning the gland away from the data.
        norm_c = max(float(v.sum()), 0.5 * n_vis0)
        missing = max(0.5 * n_vis0 - float(v.sum()), 0.0)
        cost_c = self.objective.coverage_weight * sig2 * (np.sum(v * (1.0 - wc)) + missing) / norm_c
        return cost_c, (yv, nv, deltac, v, wc, norm_c)

    def terms(self, T: np.ndarray, n_vis0: float) -> ObjectiveTerms:
        """The robust cost at pose *T* and what its linearisation needs (:meth:`linearise`).

        *n_vis0* is the coverage normaliser (:meth:`visible_weight` at the level's reference pose).
        """
        s = transform_scale(T)
        pivot = apply_transform(T, self.m.mean(axis=0))
        cost_p, prox = self._proximity(T)
        cost_c, cov = self._coverage(T, n_vis0)
        cost = cost_p + cost_c
        if self.similarity:
            # Scale prior: MRI and stereo are both metric, so only a few per cent of scale (segmentation, calibration)
            # are plausible; without it the scale drifts to swallow the tissue around the gland.
            ls = np.log(s) / self.objective.scale_prior_sd
            cost = cost + 0.05 * self.sigma**2 * ls**2
        return ObjectiveTerms(float(cost), pivot, s, prox, cov)

    def linearise(self, terms: ObjectiveTerms) -> tuple[np.ndarray, np.ndarray]:
        """IRLS-weighted residuals and their Jacobian (in the parameters about ``terms.pivot``)."""
        r, J = self._weighted_residuals(terms.prox, terms.cov, terms.pivot)
        if self.similarity:
            rs = np.zeros((1, J.shape[1]))
            k = np.sqrt(0.05 * self.sigma**2) / self.objective.scale_prior_sd
            rs[0, 6] = k
            r = np.concatenate([r, [k * np.log(terms.scale)]])
            J = np.concatenate([J, rs])
        return r, J

    def _weighted_residuals(self, prox, cov, pivot):
        """IRLS residuals (with the Welsch weights) and their Jacobians, proximity then coverage."""
        ybar, nbar, delta, wp, kappa2 = prox
        yv, nv, deltac, v, wc, norm_c = cov
        o = self.objective
        sp = np.sqrt(wp / kappa2 / len(self.d))[:, None]
        rp, Jp = self._rows(nbar, o.tangential_weight, delta, ybar, pivot, sp)
        Jp = -Jp  # the offsets are data − model
        if not len(yv):
            return rp, Jp
        sc = np.sqrt(o.coverage_weight * v * wc / norm_c)[:, None]
        rc, Jc = self._rows(nv, o.coverage_tangential_weight, deltac, yv, pivot, sc)
        return np.concatenate([rp, rc]), np.concatenate([Jp, Jc])

    def _rows(self, n, lam: float, delta, y, pivot, s):
        """Rows ``s · A δ`` of the offsets *delta* at points *y* (unit normals *n*), ``A = n nᵀ + √λ (I − n nᵀ)``,
        and their Jacobian ``s · A ∂y``."""
        A = n[:, :, None] * n[:, None, :]
        A = A + np.sqrt(lam) * (np.eye(3) - A)
        J = np.einsum("nij,njk->nik", A, _point_jacobian(y, pivot, self.similarity)) * s[:, :, None]
        return (np.einsum("nij,nj->ni", A, delta) * s).reshape(-1), J.reshape(-1, J.shape[2])
