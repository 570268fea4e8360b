"""The occluding contour: the registered structures' silhouette must lie on the view's depth steps.

Where a structure stands in front of the tissue behind it (the gland against the tissue bed, the
bladder or a vesicle against the fat beneath), the stereo reconstruction jumps in depth.  The
surface fit barely sees these steps — the points next to them are few and the cleanup drops the
steep rim — but their image position pins the slide and roll a partial front view leaves loose
(``docs/registration.md``, "The occluding contour").  :func:`depth_edges` finds the near side of every
step on the reconstruction grid; :class:`ContourTerm` pairs each with the nearest rim point of the
posed model (normal across the line of sight, facing the step, at the step's depth) and gives
point-to-line residuals in mm at that depth, in the form the point-to-plane steps take
(``plane_jacobian(y, c, g)``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ._step import robust_sd, tukey_loss, tukey_weights

#: The eight grid directions searched for the far side of a step.
_DIRECTIONS = ((0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))


@dataclass(frozen=True)
class ContourEdges:
    """The near side of the depth steps of a view.

    Attributes
    ----------
    silhouette_px
        ``(E, 2)`` where the silhouette is taken (pinhole projection, K without distortion): the
        middle between the near-side point and the far side's first point (the reconstruction
        leaves a band unmatched at a step).
    outward
        ``(E, 2)`` unit image directions from the near side to the far side.
    depth_mm
        ``(E,)`` depth of the near side.
    spacing_mm
        The samples' spacing along the outline (the grid step at the median depth).
    K
        The left camera matrix.
    rows
        ``(E,)`` the near-side points' rows in the reconstruction.
    """

    silhouette_px: np.ndarray
    outward: np.ndarray
    depth_mm: np.ndarray
    spacing_mm: float
    K: np.ndarray
    rows: np.ndarray

    def near(self, mask: np.ndarray) -> ContourEdges:
        """The edges whose near-side point is in *mask* ``(N,)`` (the same as finding them with ``near=mask``)."""
        k = np.asarray(mask, bool)[self.rows]
        return ContourEdges(
            self.silhouette_px[k], self.outward[k], self.depth_mm[k], self.spacing_mm, self.K, self.rows[k]
        )


def _pixels(xz: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels of the normalised image coordinates ``(x/z, y/z)`` (K without distortion)."""
    return xz * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])


def _image_normals(xz: np.ndarray, normals_cam: np.ndarray) -> np.ndarray:
    """The image directions (not unit) of camera-frame normals at the normalised image coordinates *xz*."""
    return normals_cam[:, :2] - xz * normals_cam[:, 2:3]


def _first_along(cell: np.ndarray, start: np.ndarray, dx: int, dy: int, k_from, reach: int):
    """The first grid point from each *start* cell along ``(dx, dy)``, from *k_from* cells on, within
    *reach* cells: its row (−1: none) and its distance in cells."""
    height, width = cell.shape
    k_from = np.broadcast_to(np.asarray(k_from), len(start))
    found, at = -np.ones(len(start), int), np.zeros(len(start), int)
    for step in range(reach):
        k = k_from + step
        gx, gy = start[:, 0] + k * dx, start[:, 1] + k * dy
        inside = (gx >= 0) & (gx < width) & (gy >= 0) & (gy < height)
        j = np.full(len(start), -1)
        j[inside] = cell[gy[inside], gx[inside]]
        fill = (found < 0) & (j >= 0)
        found[fill], at[fill] = j[fill], k[fill]
    return found, at


def depth_edges(
    points: np.ndarray,
    pixels: np.ndarray,
    step_px: float,
    near: np.ndarray,
    far: np.ndarray,
    K: np.ndarray,
    *,
    min_step_mm: float = 4.0,
    reach_cells: int = 8,
) -> ContourEdges:
    """The grid points on the near side of a depth step of more than *min_step_mm*.

    Parameters
    ----------
    points, pixels, step_px
        The reconstruction (left camera mm), its left-image pixels and their grid spacing.
    near, far
        ``(N,)`` which points may be the near side (the fitted tissue) and the far side (any tissue).
    K
        Left camera matrix.
    min_step_mm, reach_cells
        The smallest depth step, and how many grid cells away (along 8 directions) the far side
        may be found past the unmatched band.
    """
    pts = np.asarray(points, float).reshape(-1, 3)
    Km = np.asarray(K, float)
    empty = ContourEdges(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), 1.0, Km, np.zeros(0, int))
    if len(pts) < 4 or not step_px:
        return empty
    g = np.round(np.asarray(pixels, float).reshape(-1, 2) / step_px).astype(int)
    g -= g.min(axis=0)
    width, height = g.max(axis=0) + 1
    cell = -np.ones((height, width), int)  # the row of the point in each grid cell
    cell[g[:, 1], g[:, 0]] = np.arange(len(pts))
    uv = _pixels(pts[:, :2] / pts[:, 2:3], Km)
    direction, offset, count = np.zeros((len(pts), 2)), np.zeros((len(pts), 2)), np.zeros(len(pts))
    z = pts[:, 2]
    # only points with something deeper by the step within reach can be a near side
    depth = np.full((height, width), -np.inf)
    depth[g[:, 1], g[:, 0]] = z
    deepest = ndimage.maximum_filter(depth, size=2 * reach_cells + 1, mode="constant", cval=-np.inf)
    near_rows = np.flatnonzero(np.asarray(near, bool) & (deepest[g[:, 1], g[:, 0]] - z > min_step_mm))
    far = np.asarray(far, bool)
    for dx, dy in _DIRECTIONS:
        j, k = _first_along(cell, g[near_rows], dx, dy, 1, reach_cells)
        # a step, confirmed on both sides: the point past the far one is as deep, the one behind the
        # near one as near (an isolated outlier makes neither side)
        j2, _ = _first_along(cell, g[near_rows], dx, dy, k + 1, reach_cells)
        back, _ = _first_along(cell, g[near_rows], -dx, -dy, 1, reach_cells)
        ok = (j >= 0) & (j2 >= 0) & (back >= 0)
        i, j, j2, back = near_rows[ok], j[ok], j2[ok], back[ok]
        step = far[j] & (z[j] - z[i] > min_step_mm) & (z[j2] - z[i] > min_step_mm)
        step &= np.abs(z[back] - z[i]) < min_step_mm
        i, j = i[step], j[step]
        d = uv[j] - uv[i]
        length = np.linalg.norm(d, axis=1)
        direction[i] += d / length[:, None]
        offset[i] += d
        count[i] += 1
    e = np.flatnonzero(count > 0)
    summed = np.linalg.norm(direction[e], axis=1)
    e, summed = e[summed > 0.3 * count[e]], summed[summed > 0.3 * count[e]]  # steps that agree on a side
    if not len(e):
        return empty
    spacing = float(step_px * np.median(pts[e, 2]) / Km[0, 0])
    outward = direction[e] / summed[:, None]
    # the band's width across the outline: the mean offset to the far side, along the outward normal
    across = np.einsum("ij,ij->i", offset[e], outward) / count[e]
    silhouette = uv[e] + outward * (0.5 * across)[:, None]
    return ContourEdges(silhouette, outward, pts[e, 2], spacing, Km, e)


@dataclass(frozen=True)
class ContourTerm:
    """The occluding-contour residuals of a view (:func:`depth_edges`).

    Attributes
    ----------
    edges
        The view's depth steps.
    weight
        What one edge sample weighs in a fit, in 2 mm data voxels (the fits multiply it by their
        mean data weight).
    kernel_mm, radius_mm, max_depth_gap_mm, rim_cos
        Tukey width of the residuals; how far (at the step's depth) a rim point may be from its
        step; the largest depth difference between them; the rim: ``|cos(normal, line of sight)|``
        under this.
    min_pairs
        Fewer pairs make no rows.
    refresh
        A fit searches its pairs every *refresh* steps and moves the last ones' model points in
        between (:meth:`rows_at`); 1: every step.  The views use every 3rd
        (``ViewOptions.contour_refresh``): it kept the surgical views' counts, every 5th lost one
        (``docs/registration.md``, "The occluding contour").
    """

    edges: ContourEdges
    weight: float = 0.3
    kernel_mm: float = 2.0
    radius_mm: float = 3.0
    max_depth_gap_mm: float = 6.0
    rim_cos: float = 0.2
    min_pairs: int = 5
    refresh: int = 1
    _models: dict = field(default_factory=dict, compare=False, repr=False)

    def _model_terms(self, model_points: np.ndarray, model_normals: np.ndarray):
        """The model with ``n · m``, ``|m|²`` and both transposed, once per model array (a fit passes the same
        arrays every step)."""
        entry = self._models.get(id(model_points))
        if entry is None or entry[0] is not model_points or entry[1] is not model_normals:
            m, n = model_points, model_normals
            entry = (m, n, np.einsum("ij,ij->i", n, m), np.einsum("ij,ij->i", m, m))
            entry += (np.ascontiguousarray(m.T), np.ascontiguousarray(n.T))
            self._models[id(model_points)] = entry
        return entry

    def _edge_distance(self):
        """A lower bound of the image distance to the nearest edge: ``(map in px over 4 px cells, cell, origin)``.

        Built once per term; :meth:`_rims` drops the rim points it puts beyond any pairing (an exact cull).
        """
        entry = self._models.get("edge_distance")
        if entry is None:
            cell, u = 4.0, self.edges.silhouette_px
            origin = u.min(axis=0) - 64.0
            ij = ((u - origin) // cell).astype(int)
            occupied = np.ones(tuple(ij.max(axis=0)[::-1] + 33), bool)
            occupied[ij[:, 1], ij[:, 0]] = False
            # two points in cells D apart are at least (D − √2) cells apart (OpenCV's exact EDT, in float32:
            # 1e-3 cells more margin than its rounding needs)
            cells = cv2.distanceTransform(occupied.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
            lower = (cells.astype(float) - np.sqrt(2.0) - 1e-3) * cell
            entry = self._models["edge_distance"] = (lower, cell, origin)
        return entry

    def _near_edges(self, u: np.ndarray, bound: float) -> np.ndarray:
        """Which image points *u* may lie within *bound* px of an edge."""
        lower, cell, origin = self._edge_distance()
        # a point off the map is at least as far from every edge as its clamp onto it (the map's box holds them)
        ij = np.clip(((u - origin) // cell).astype(int), 0, (lower.shape[1] - 1, lower.shape[0] - 1))
        return lower[ij[:, 1], ij[:, 0]] < bound

    def _rims(self, Ts: np.ndarray, model_points: np.ndarray, model_normals: np.ndarray):
        """The rims of the model at each pose of *Ts* (K, 4, 4) that may pair with an edge: pose index, camera
        points, outward image normals, pixels, and each pose's pairing bound (px).

        The rim is found in the model frame (the camera centre brought there), so only its points are
        transformed; the bound is ``radius_mm`` at the median depth of the pose's whole rim.
        """
        R, t = Ts[:, :3, :3], Ts[:, :3, 3]
        centres = -np.einsum("kji,kj->ki", R, t)  # the camera centres in the model frame
        m, nrm, n_dot_m, m_sq, m_t, nrm_t = self._model_terms(model_points, model_normals)
        cos_len = n_dot_m - centres @ nrm_t  # n · (m − centre), (K, N)
        ray_sq = m_sq - 2.0 * (centres @ m_t) + np.einsum("ki,ki->k", centres, centres)[:, None]
        rim = cos_len * cos_len < (self.rim_cos**2) * ray_sq
        K, f = self.edges.K, float(self.edges.K[0, 0])
        parts, bounds = [], np.zeros(len(Ts))
        for k in range(len(Ts)):  # one pose at a time: plain matrix products, no per-point rotations
            point = np.flatnonzero(rim[k])
            X = m[point] @ R[k].T + t[k]
            front = X[:, 2] > 0
            X, point = X[front], point[front]
            if not len(X):
                continue
            bounds[k] = self.radius_mm * f / np.median(X[:, 2])
            # the rim with its normals, where it could meet an edge
            xz = X[:, :2] / X[:, 2:3]
            u = _pixels(xz, K)
            near = self._near_edges(u, bounds[k])
            X, u, xz, point = X[near], u[near], xz[near], point[near]
            image_n = _image_normals(xz, nrm[point] @ R[k].T)
            length = np.linalg.norm(image_n, axis=1)
            ok = length > 1e-9
            parts.append((np.full(int(ok.sum()), k), X[ok], image_n[ok] / length[ok, None], u[ok], point[ok]))
        if not parts:
            return np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int), bounds
        pose, X, nu, u, point = (np.concatenate(a) for a in zip(*parts))
        return pose, X, nu, u, point, bounds

    def paired_many(self, Ts: np.ndarray, model_points: np.ndarray, model_normals: np.ndarray) -> list:
        """Per pose of *Ts* (K, 4, 4), the model's rim found for all of them at once: ``(losses, rows, pairs)``.

        Each edge pairs with the nearest rim point of the posed model within ``radius_mm`` that faces its step at
        its depth.  *losses* ``(E,)`` are the edges' Tukey losses (0–1, 1 where no rim point meets an edge); *rows*
        the paired rim points ``y`` (camera mm), gradients ``g``, residuals ``r`` (mm) and Tukey weights, None
        with fewer than ``min_pairs`` pairs (``r − plane_jacobian(y, c, g) @ x`` is the residual after the step
        *x*, rotation about *c* and translation, as for the point-to-plane rows); *pairs* the ``(edges, model
        points)`` that :meth:`rows_at` moves, or None.
        """
        Ts = np.asarray(Ts, float).reshape(-1, 4, 4)
        n_edges = len(self.edges.silhouette_px)
        out: list = [(np.ones(n_edges), None, None) for _ in Ts]
        if n_edges < self.min_pairs:
            return out
        pose, X, nu, u, point, bounds = self._rims(Ts, model_points, model_normals)
        for k in np.unique(pose):
            sel = pose == k
            out[k] = self._pairs(X[sel], nu[sel], u[sel], point[sel], float(bounds[k]))
        return out

    def rows_at(self, T: np.ndarray, model_points: np.ndarray, model_normals: np.ndarray, pairs) -> tuple:
        """``(losses, rows)`` as :meth:`evaluate`'s, at *T* for the *pairs* another pose made (the model points
        kept, not searched again): what a fit between two pairing refreshes uses."""
        loss_all = np.ones(len(self.edges.silhouette_px))
        if pairs is None:
            return loss_all, None
        edge, point = pairs
        R, t = T[:3, :3], T[:3, 3]
        X = model_points[point] @ R.T + t
        xz = X[:, :2] / X[:, 2:3]
        image_n = _image_normals(xz, model_normals[point] @ R.T)
        nu = image_n / np.maximum(np.linalg.norm(image_n, axis=1), 1e-9)[:, None]
        return self._rows(edge, X, nu, _pixels(xz, self.edges.K), loss_all)

    def step_rows(self, Ts: np.ndarray, model_points: np.ndarray, model_normals: np.ndarray, pairs, step: int) -> list:
        """``(losses, rows, pairs)`` at each pose of *Ts* on step *step* of a fit: its pairs searched every
        ``refresh`` steps (:meth:`paired_many`), the *pairs* of each pose's last search moved in between."""
        if step % self.refresh == 0:
            return self.paired_many(Ts, model_points, model_normals)
        return [(*self.rows_at(T, model_points, model_normals, p), p) for T, p in zip(Ts, pairs)]

    def _pairs(self, X: np.ndarray, nu: np.ndarray, u: np.ndarray, point: np.ndarray, bound: float):
        """One pose's :meth:`paired_many` from its rim near the edges: camera points, image normals, pixels,
        model point indices."""
        e = self.edges
        loss_all = np.ones(len(e.silhouette_px))
        if len(X) < self.min_pairs:
            return loss_all, None, None
        dist, j = cKDTree(u).query(e.silhouette_px, k=4, distance_upper_bound=bound)
        found = dist < bound
        j = np.where(found, j, 0)
        good = found & (np.einsum("ekd,ed->ek", nu[j], e.outward) > 0.5)
        good &= np.abs(X[j, 2] - e.depth_mm[:, None]) < self.max_depth_gap_mm
        hit = np.flatnonzero(good.any(axis=1))
        i = j[hit, good[hit].argmax(axis=1)]  # the nearest that faces the step at its depth
        losses, rows = self._rows(hit, X[i], nu[i], u[i], loss_all)
        return losses, rows, ((hit, point[i]) if rows is not None else None)

    def _rows(self, hit: np.ndarray, y: np.ndarray, n2: np.ndarray, u: np.ndarray, loss_all: np.ndarray):
        """Losses of all edges and the rows of the *hit* edges, paired with camera points *y* (image normals
        *n2*, pixels *u*)."""
        f = float(self.edges.K[0, 0])
        r = np.einsum("ij,ij->i", n2, self.edges.silhouette_px[hit] - u) * y[:, 2] / f
        loss_all[hit] = tukey_loss(r, self.kernel_mm)
        if len(hit) < self.min_pairs:
            return loss_all, None
        # d(image offset · normal) in mm at the rim's depth, per camera-frame displacement of y
        g = np.column_stack([n2[:, 0], n2[:, 1], -(y[:, 0] * n2[:, 0] + y[:, 1] * n2[:, 1]) / y[:, 2]])
        return loss_all, (y, g, r, tukey_weights(r, self.kernel_mm))

    def evaluate(self, T: np.ndarray, model_points: np.ndarray, model_normals: np.ndarray):
        """:meth:`paired_many`'s ``(losses, rows)`` at one pose *T*."""
        return self.paired_many(np.asarray(T, float)[None], model_points, model_normals)[0][:2]

    def variance(self, r: np.ndarray, model_error_mm: float, correlation_mm: float) -> float:
        """Variance per residual for the pose covariance: the residuals' robust scale, plus the
        model's own error, correlated along the outline over *correlation_mm* (so it averages
        over ``length / correlation_mm`` samples only)."""
        return robust_sd(r) ** 2 + model_error_mm**2 * max(1.0, correlation_mm / self.edges.spacing_mm)


__all__ = ["ContourEdges", "ContourTerm", "depth_edges"]
