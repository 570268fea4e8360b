"""Landmark-free surface registration with fuzzy correspondences (proximity + coverage).

After Kolagunda et al., "Robust Shape Registration using Fuzzy Correspondences"
(arXiv 1702.05664), the method of the RALP mixed-reality paper: solve for the
transformation only; every point is softly matched to its neighbours on the
other shape with Gaussian weights of width σ, and the objective rewards

* **proximity** — every data point lies near the model surface
  (soft point-to-plane distance, with a small tangential term), and
* **coverage** — every *camera-facing* model point inside the data's image
  footprint has data near it (soft point-to-point distance),

each through the bounded Welsch kernel ``σ²(1 − exp(−e²/2σ²))`` so that
outliers cost a constant and pull nothing.  Coverage is what stops the pose
sliding or rolling onto a patch of a partial view (and the scale collapsing in
similarity mode).  The 6 (rigid) or 7 (similarity) parameters are found by
Levenberg–Marquardt on the iteratively re-weighted residuals, coarse to fine
over point resolution and kernel width, started from the scene prior.  The
fuzzy levels find the basin; a robust point-to-plane polish on all the front
data (count-weighted voxel means) then pins the roll about the gland's long
axis that a partial view leaves loose.  See ``docs/registration.md`` for the
objective, schedule, measured figures and failure criteria.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..log import get_logger
from ..transforms import R_LPS_TO_CAMERA_PRIOR, apply_transform, make_transform, rotation_angle_deg
from ._step import apply_step, point_to_plane_step
from .confidence import ConfidenceParams, predict_registration_error
from .prior import (
    DEFAULT_CENTRAL_FRACTION,
    camera_facing,
    initial_transform,
    perturbed_starts,
    robust_center,
    select_central_region,
)
from .result import INLIER_THRESHOLD_MM, RegistrationResult, residual_summary

log = get_logger("register")

#: Pre-op structures used as context around the prostate when their points exist
#: (the rectum lies behind the gland and the tumour inside it: neither is seen).
CONTEXT_ORGANS = ("bladder", "seminal_vesicles", "urethra", "nvb_left", "nvb_right")


@dataclass
class RegistrationOptions:
    """Settings of :func:`register_surface` (the defaults are the measured ones).

    Attributes
    ----------
    central_fraction
        Share of the image area, centred, whose points are used (when pixels or K are given).
    levels
        Coarse-to-fine schedule: ``(voxel_mm, sigma_mm)`` per level — the point
        resolution (voxel-grid subsampling of both clouds) and the Gaussian kernel width.
    coverage_weight
        Weight of the coverage term relative to proximity.
    tangential_weight
        Weight of the tangential part of the data → model offset (0 = pure point-to-plane).
    coverage_tangential_weight
        The same for the model → data offset of the coverage term.  Larger than for
        proximity: it is what makes a model point beyond the data's edge count as uncovered.
    occluder_kernel_ratio
        Kernel width, relative to σ, for data points in front of the model surface
        (possible occluders such as the tissue around the gland).
    context_weight
        Weight of the context structures' points in the coverage term (prostate: 1), when
        ``context_in_fuzzy``.
    context_in_fuzzy
        Also fit the context structures in the fuzzy levels (by default they only refine
        the prostate's result: from a pose still far off they pull into wrong minima).
    context_max_change_deg, context_max_change_mm
        The context refinement is kept only within these changes of the prostate's result.
    nonrigid, nonrigid_controls, nonrigid_width_mm, nonrigid_max_displacement_mm
        After the rigid fit, also fit a smooth displacement of the prostate surface along
        its normals (:func:`ralpmr.register.nonrigid.refine_nonrigid`: that many Gaussian
        basis functions of that width, bounded); the rigid ``T_mri_to_camera`` is kept
        as it is.  Rigid mode only.
    n_neighbours
        Neighbours in each fuzzy correspondence.
    grid_cell_mm
        Smallest cell of the neighbour lookup grids (the level's voxel otherwise).
    max_iterations
        LM iterations per level and start.
    step_tolerance
        A level has converged when its last accepted step is below this (degrees and mm).
    start_angle_deg
        Angle of the extra starts about the camera axes (0: a single start).
    single_base_start
        Of the given pose and the prior/data-derived one, start only from the one with
        the lower coarse-level cost.
    n_refine
        Best coarse-level starts carried on to the finer levels.
    facing_min_cos
        Minimum cosine between a model normal and the direction to the camera for the
        point to count as visible.
    footprint_cell_mm
        Cell size (at the data's depth) of the data's image footprint.
    inlier_threshold_mm
        Residual under which a data point is an inlier, and distance under which a
        visible model point is covered.
    min_data_points
        Fewer data points than this in the region → failed.
    refine_wide, refine_thresholds_mm, refine_iterations, refine_adaptive_min_mm
        Final robust point-to-plane refinement (Tukey kernel annealed through the
        thresholds, then, with ``refine_adaptive_min_mm``, one stage at three robust
        standard deviations of the residuals) on *all* the data in front of the camera,
        not only the central region: the gland's flanks and outline, outside the central
        region, are what pin the roll/slide that a central patch leaves loose.  Data on
        other tissue is rejected by the kernel.
    refine_voxel_mm, refine_model_voxel_mm
        Voxel sizes of the refinement's data (means weighted by their counts, which
        keeps the information of every point: with 1 mm noise a random subsample leaves
        the roll loose by several degrees) and model.
    refine_max_change_deg, refine_max_change_mm, refine_max_cost_increase
        The refinement is kept only within these changes of the fuzzy result, and when
        it raises the finest level's fuzzy (proximity + coverage) cost by at most this
        fraction: the fuzzy objective is flat along the roll/slide that the refinement
        pins, while a slide onto other surfaces costs coverage.
    max_mean_residual_mm, min_inlier_fraction, min_coverage
        Plausibility limits; outside them the result is failed.
    scale_limits
        Plausible range of the similarity scale.
    scale_prior_sd
        Standard deviation of the log-scale prior centred on 1 (similarity mode).
    max_prior_deviation_deg
        A rotation farther than this from the RALP view prior is implausible for the
        standard port placement → failed.
    max_extent_ratio
        Model/data extent ratio beyond which the two are taken to be in different units.
    confidence, confidence_params
        Predict the error of the final pose at the target (:mod:`ralpmr.register.confidence`:
        pose covariance of the final fit and restarts along its loosest axes) and fail the
        result when it exceeds ``confidence_params.max_predicted_tre_mm`` (or the rotation
        limit).
    basin_hops, basin_hop_min_gain
        When one of the confidence restarts settles on a pose whose cost is below
        ``basin_hop_min_gain`` × the final cost, the pose moves there and the prediction is
        redone (at most ``basin_hops`` times): the final fit had stopped in a local minimum.
    max_model_points, max_data_points, coarse_max_data_points
        Caps per level (random subsample after the voxel grid) that bound the time;
        the data cap of the levels before the last is the smaller ``coarse_max_data_points``.
    """

    central_fraction: float = DEFAULT_CENTRAL_FRACTION
    levels: tuple[tuple[float, float], ...] = ((3.0, 4.0), (1.5, 2.0))
    coverage_weight: float = 1.0
    tangential_weight: float = 0.05
    coverage_tangential_weight: float = 0.3
    occluder_kernel_ratio: float = 0.75
    context_weight: float = 0.5
    n_neighbours: int = 6
    grid_cell_mm: float = 1.5
    max_iterations: int = 20
    step_tolerance: float = 0.02
    start_angle_deg: float = 0.0
    single_base_start: bool = True
    n_refine: int = 2
    facing_min_cos: float = 0.1
    footprint_cell_mm: float = 3.0
    inlier_threshold_mm: float = INLIER_THRESHOLD_MM
    min_data_points: int = 300
    max_mean_residual_mm: float = 2.0
    min_inlier_fraction: float = 0.3
    min_coverage: float = 0.5
    scale_limits: tuple[float, float] = (0.8, 1.25)
    scale_prior_sd: float = 0.1
    max_prior_deviation_deg: float = 45.0
    max_extent_ratio: float = 20.0
    max_model_points: int = 1000
    max_data_points: int = 1000
    coarse_max_data_points: int = 1000
    refine_wide: bool = True
    refine_thresholds_mm: tuple[float, ...] = (4.0, 2.0)
    refine_iterations: int = 20
    refine_voxel_mm: float = 2.0
    refine_adaptive_min_mm: float | None = 1.0
    context_in_fuzzy: bool = False
    nonrigid: bool = False
    nonrigid_controls: int = 48
    nonrigid_width_mm: float = 12.0
    nonrigid_max_displacement_mm: float = 3.0
    context_max_change_deg: float = 3.0
    context_max_change_mm: float = 2.0
    refine_model_voxel_mm: float = 1.0
    refine_max_change_deg: float = 25.0
    refine_max_change_mm: float = 10.0
    refine_max_cost_increase: float = 0.10
    confidence: bool = True
    confidence_params: ConfidenceParams = field(default_factory=ConfidenceParams)
    basin_hops: int = 3
    basin_hop_min_gain: float = 0.95
    seed: int = 0
    extra: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- helpers


def refine_point_to_plane(T: np.ndarray, model_points: np.ndarray, model_normals: np.ndarray, data_points: np.ndarray,
                          thresholds_mm=(4.0, 2.0), iterations: int = 15, facing_min_cos: float = 0.0,
                          data_weights: np.ndarray | None = None, max_step_deg: float = 2.0,
                          adaptive_min_mm: float | None = None, info: dict | None = None) -> np.ndarray:
    """Robust point-to-plane Gauss–Newton refinement of a rigid ``T_mri_to_camera``.

    Each data point is paired with its nearest model point (looked up in the model
    frame, so the tree is built once); pairs whose model point faces away from the
    camera are dropped.  Residuals are signed distances along the model normal,
    weighted by Tukey's biweight with width *k* annealed through *thresholds_mm* (points
    farther than *k* get no weight, so other tissue in the view does not pull) and by
    *data_weights* (the point counts of voxel-averaged data, which keeps the
    information of every stereo point at a fraction of the cost).  Steps are damped
    small rotations about the weighted centre plus a translation, capped at
    *max_step_deg* and half the kernel per iteration.

    With *adaptive_min_mm*, one more stage follows at three robust standard deviations
    of the last residuals (not below *adaptive_min_mm*) when that is tighter than the
    last threshold: low-noise stereo is then fitted with a kernel to match, while
    noisy data keep the wider one (a kernel near the noise level throws information away).
    *info*, when given, receives the thresholds used and the iterations per threshold.

    Returns
    -------
    (4, 4) array
        The refined transform (the input when too few points fall within the kernel).
    """
    T = np.asarray(T, dtype=float).copy()
    m = np.asarray(model_points, dtype=float)
    nrm = np.asarray(model_normals, dtype=float)
    d = np.asarray(data_points, dtype=float)
    dw = np.ones(len(d)) if data_weights is None else np.asarray(data_weights, dtype=float)
    tree = cKDTree(m)
    # Data that no kernel width can reach are dropped once, not looked up every iteration.
    reach = 1.5 * max(thresholds_mm)
    dist, _ = tree.query((d - T[:3, 3]) @ T[:3, :3], k=1, distance_upper_bound=reach + 2.0 * max(thresholds_mm))
    near = np.isfinite(dist)
    d, dw = d[near], dw[near]
    schedule = [float(k) for k in thresholds_mm]
    used: list[int] = []
    stage = 0
    r = np.zeros(0)
    while stage < len(schedule):
        k = schedule[stage]
        stage += 1
        used.append(0)
        for _ in range(iterations):
            used[-1] += 1
            R, t = T[:3, :3], T[:3, 3]
            # a tight bound on the full distance: pairs with the rim of a partial model pull sideways
            dist, j = tree.query((d - t) @ R, k=1, distance_upper_bound=1.5 * k)
            ok = np.flatnonzero(np.isfinite(dist))
            yj = m[j[ok]] @ R.T + t
            nj = nrm[j[ok]] @ R.T
            facing = np.einsum("ij,ij->i", nj, -yj) > facing_min_cos * np.linalg.norm(yj, axis=1)
            if facing.sum() < 50:
                break
            ok, yj, nj = ok[facing], yj[facing], nj[facing]
            r = np.einsum("ij,ij->i", d[ok] - yj, nj)
            u = np.abs(r) / k
            w = np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0) * dw[ok]
            if np.count_nonzero(w) < 20:
                break
            c, x, _ = point_to_plane_step(yj, nj, r, w, max_step_deg)
            shift = np.linalg.norm(x[3:])
            if shift > 0.5 * k:
                x[3:] *= 0.5 * k / shift
            T = apply_step(T, c, x)
            # the wider kernels only bring the pose into the last one's reach
            tol = 0.02 if stage >= len(schedule) else 0.1
            if np.linalg.norm(x[:3]) < np.radians(tol) and np.linalg.norm(x[3:]) < tol:
                break
        if adaptive_min_mm is not None and stage == len(thresholds_mm) and len(r):
            sd = 1.4826 * float(np.median(np.abs(r[np.abs(r) < k])))
            k_fit = max(float(adaptive_min_mm), 3.0 * sd)
            if k_fit < 0.9 * k:
                schedule.append(k_fit)
    if info is not None:
        info.update(thresholds_mm=schedule, iterations=used)
    return T


def voxel_downsample(points: np.ndarray, voxel: float, normals: np.ndarray | None = None, return_counts: bool = False):
    """Average the points (and normals) falling in each cubic voxel of side *voxel* mm.

    Evens out the density (stereo is denser near the camera) as well as reducing it.
    Returns ``points``, ``(points, normals)``, or either with the per-voxel point
    counts appended when *return_counts* (weights that keep a least-squares fit to
    the averages close to one on every point).
    """
    p = np.asarray(points, dtype=float)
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
    result = (out,) if normals is None else (out, nrm)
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


def _robust_extent(points: np.ndarray) -> float:
    lo, hi = np.percentile(points, [5, 95], axis=0)
    return float(np.linalg.norm(hi - lo))


def _skew(v: np.ndarray) -> np.ndarray:
    """Batched cross-product matrices [v]_x of (N, 3) vectors → (N, 3, 3)."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def _point_jacobian(x: np.ndarray, pivot: np.ndarray, similarity: bool) -> np.ndarray:
    """d x' / d params of x' = exp(s) R(ω)(x − c) + c + t at 0, for (N, 3) camera points → (N, 3, 6|7)."""
    v = x - pivot
    J = np.zeros((len(x), 3, 7 if similarity else 6))
    J[:, :, :3] = -_skew(v)
    J[:, 0, 3] = J[:, 1, 4] = J[:, 2, 5] = 1.0
    if similarity:
        J[:, :, 6] = v
    return J


def _increment(params: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    Rd = Rotation.from_rotvec(params[:3]).as_matrix()
    s = float(np.exp(params[6])) if len(params) > 6 else 1.0
    return make_transform(s * Rd, pivot - s * Rd @ pivot + params[3:6])


def _scale_of(T: np.ndarray) -> float:
    return float(np.cbrt(abs(np.linalg.det(T[:3, :3]))))


class Footprint:
    """Where the data is seen in the image: an occupancy grid over (x/z, y/z).

    Coverage only asks for data where data could have been seen; model points
    that project outside it (cropped by the central region, or off the
    reconstruction's valid area) are not counted as uncovered.  :meth:`weight`
    fades from 0 at the edge to 1 two cells inside, so that the objective stays
    continuous as model points cross the edge.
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

    def contains(self, points_cam: np.ndarray) -> np.ndarray:
        return self.weight(points_cam) > 0.5

    def depth_at(self, points_cam: np.ndarray) -> np.ndarray:
        """Depth of the observed surface along each point's line of sight (bilinear)."""
        c = self._cells(points_cam)
        return ndimage.map_coordinates(self.depth, c.T, order=1, mode="nearest")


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


class _Level:
    """One resolution level: subsampled clouds, their trees, kernel width."""

    def __init__(self, model, normals, data, footprint, sigma, opts: RegistrationOptions, similarity: bool, voxel: float,
                 weights: np.ndarray | None = None):
        self.m, self.n, self.d = model, normals, data
        self.mw = np.ones(len(model)) if weights is None else np.asarray(weights, dtype=float)
        cell = max(opts.grid_cell_mm, voxel)
        self.mgrid = NeighbourGrid(model, cell, opts.n_neighbours, 3.0 * sigma)
        self.dgrid = NeighbourGrid(data, cell, max(3, opts.n_neighbours // 2), 3.0 * sigma)
        self.footprint = footprint
        self.sigma = float(sigma)
        self.opts = opts
        self.similarity = similarity
        self.n_vis0: float | None = None
        self.occlusion_mm = max(self.sigma, opts.inlier_threshold_mm)

    def visibility(self, y: np.ndarray, ny: np.ndarray) -> np.ndarray:
        """Soft visibility in [0, 1]: facing the camera (fading in over 0.25 in cosine) × in the footprint."""
        dist = np.linalg.norm(y, axis=1)
        cos = -np.einsum("ij,ij->i", ny, y) / np.maximum(dist, 1e-12)
        facing = np.clip((cos - self.opts.facing_min_cos) / 0.25, 0.0, 1.0)
        v = facing
        m = v > 0
        v[m] *= self.footprint.weight(y[m])
        # Occlusion: a model point behind the observed surface (other tissue in front of
        # it) cannot be seen, so it is neither covered nor uncovered.  A point in front
        # of the observed surface keeps its weight and, having no data near it, costs.
        m = v > 0
        ahead = self.footprint.depth_at(y[m]) - y[m, 2]
        v[m] *= np.clip((ahead + 2.0 * self.occlusion_mm) / self.occlusion_mm, 0.0, 1.0)
        return v

    def evaluate(self, T: np.ndarray, need_jacobian: bool = True):
        """Robust cost, weighted residuals and their Jacobian at pose *T*."""
        s = _scale_of(T)
        R = T[:3, :3] / s
        t = T[:3, 3]
        sig2 = self.sigma**2
        pivot = apply_transform(T, self.m.mean(axis=0))

        # Proximity: data → model, soft point-to-plane; looked up in the model frame (fixed grid).
        q = ((self.d - t) @ R) / s
        dist, idx = self.mgrid.query(q)
        dist = dist * s
        far_p = ~np.isfinite(dist[:, 0])
        dist[far_p] = 0.0
        a = np.exp(-(dist**2 - dist.min(axis=1, keepdims=True) ** 2) / (2 * sig2))
        a /= a.sum(axis=1, keepdims=True)
        ybar = np.einsum("nk,nki->ni", a, self.m[idx]) @ (s * R).T + t
        nbar = np.einsum("nk,nki->ni", a, self.n[idx]) @ R.T
        nbar /= np.maximum(np.linalg.norm(nbar, axis=1, keepdims=True), 1e-12)
        delta = self.d - ybar
        en = np.einsum("ni,ni->n", nbar, delta)
        et = delta - en[:, None] * nbar
        lam = self.opts.tangential_weight
        eps2 = en**2 + lam * np.einsum("ni,ni->n", et, et)
        # Asymmetric kernel: a data point in front of the model surface may be tissue
        # occluding the gland, so it stops counting sooner (width κσ) than a point
        # behind the surface, where the model itself would hide it (width σ).
        kappa2 = np.where(en > 0, self.opts.occluder_kernel_ratio**2, 1.0)
        wp = np.exp(-eps2 / (2 * sig2 * kappa2))
        wp[far_p] = 0.0
        cost_p = sig2 * np.sum(1.0 - wp) / len(self.d)

        # Coverage: visible model → data, soft point-to-plane with a tangential part.
        y = self.m @ (s * R).T + t
        ny = self.n @ R.T
        v_all = self.visibility(y, ny) * self.mw
        vis = v_all > 0
        v = v_all[vis]
        if self.n_vis0 is None:
            self.n_vis0 = max(float(v.sum()), 1.0)
        yv = y[vis]
        beta = self.opts.coverage_weight
        lam_c = self.opts.coverage_tangential_weight
        if len(yv):
            dc, jc = self.dgrid.query(yv)
            far_c = ~np.isfinite(dc[:, 0])
            dc[far_c] = 0.0
            b = np.exp(-(dc**2 - dc.min(axis=1, keepdims=True) ** 2) / (2 * sig2))
            b /= b.sum(axis=1, keepdims=True)
            dbar = np.einsum("nk,nki->ni", b, self.d[jc])
            deltac = yv - dbar
            nv = ny[vis]
            ecn = np.einsum("ni,ni->n", nv, deltac)
            ec2 = ecn**2 + lam_c * (np.einsum("ni,ni->n", deltac, deltac) - ecn**2)
            wc = np.exp(-ec2 / (2 * sig2))
            wc[far_c] = 0.0
        else:
            deltac = np.zeros((0, 3))
            wc = np.zeros(0)
        # Visibility lost since the start of the level counts as uncovered, so that the
        # objective does not reward turning the gland away from the data.
        norm_c = max(float(v.sum()), 0.5 * self.n_vis0)
        missing = max(0.5 * self.n_vis0 - float(v.sum()), 0.0)
        cost_c = beta * sig2 * (np.sum(v * (1.0 - wc)) + missing) / norm_c
        cost = cost_p + cost_c
        if self.similarity:
            # Scale prior: MRI and stereo are both metric, so only a few per cent of scale
            # (segmentation, calibration) are plausible; without it the scale drifts to
            # swallow the tissue around the gland.
            ls = np.log(s) / self.opts.scale_prior_sd
            cost = cost + 0.05 * sig2 * ls**2
        if not need_jacobian:
            return cost, None, None, pivot

        # Weighted residuals (IRLS with the Welsch weights) and Jacobians.
        A = nbar[:, :, None] * nbar[:, None, :]
        A = A + np.sqrt(lam) * (np.eye(3) - A)
        rp = np.einsum("nij,nj->ni", A, delta)
        Jp = -np.einsum("nij,njk->nik", A, _point_jacobian(ybar, pivot, self.similarity))
        sp = np.sqrt(wp / kappa2 / len(self.d))[:, None]
        rp = (rp * sp).reshape(-1)
        Jp = (Jp * sp[:, :, None]).reshape(-1, Jp.shape[2])
        if len(yv):
            Ac = nv[:, :, None] * nv[:, None, :]
            Ac = Ac + np.sqrt(lam_c) * (np.eye(3) - Ac)
            Jc = np.einsum("nij,njk->nik", Ac, _point_jacobian(yv, pivot, self.similarity))
            sc = np.sqrt(beta * v * wc / norm_c)[:, None]
            rc = (np.einsum("nij,nj->ni", Ac, deltac) * sc).reshape(-1)
            Jc = (Jc * sc[:, :, None]).reshape(-1, Jc.shape[2])
            r = np.concatenate([rp, rc])
            J = np.concatenate([Jp, Jc])
        else:
            r, J = rp, Jp
        if self.similarity:
            rs = np.zeros((1, J.shape[1]))
            k = np.sqrt(0.05 * sig2) / self.opts.scale_prior_sd
            rs[0, 6] = k
            r = np.concatenate([r, [k * np.log(s)]])
            J = np.concatenate([J, rs])
        return cost, r, J, pivot


def _levenberg_marquardt(level: _Level, T: np.ndarray, max_iterations: int, step_tolerance: float = 1e-3):
    """LM on the IRLS-weighted residuals; a step is kept only if the robust cost drops.

    Fixed soft correspondences make the Gauss–Newton step short in the directions
    where the cost only drops once the correspondences are recomputed (sliding on a
    curved patch), so an accepted step is extrapolated (×2, ×4, …) while the true
    cost keeps falling — a line search along the LM direction.
    """
    cost, r, J, pivot = level.evaluate(T)
    mu = 1e-3
    converged = False
    last_step = np.inf
    it = 0
    rel = 1.0
    for it in range(1, max_iterations + 1):
        H = J.T @ J
        g = J.T @ r
        diag = np.maximum(np.diag(H), 1e-9)
        accepted = False
        while mu < 1e8:
            try:
                step = np.linalg.solve(H + mu * np.diag(diag), -g)
            except np.linalg.LinAlgError:
                mu *= 10
                continue
            T_new = _increment(step, pivot) @ T
            c_new = level.evaluate(T_new, need_jacobian=False)[0]
            if c_new <= cost:
                alpha = 1.0
                while alpha < 8:
                    T_try = _increment(2.0 * alpha * step, pivot) @ T
                    c_try = level.evaluate(T_try, need_jacobian=False)[0]
                    if c_try >= c_new:
                        break
                    alpha, T_new, c_new = 2.0 * alpha, T_try, c_try
                rel = (cost - c_new) / max(cost, 1e-12)
                cost, r, J, pivot = level.evaluate(T_new)
                T = T_new
                mu = max(mu / 3.0, 1e-7)
                accepted = True
                last_step = alpha * max(np.degrees(np.linalg.norm(step[:3])), np.linalg.norm(step[3:6]))
                break
            mu *= 4.0
        if not accepted:
            # No descent direction left: at a (local) optimum.
            converged = True
            last_step = 0.0
            break
        if last_step < step_tolerance or rel < 1e-7:
            converged = True
            break
    return T, cost, converged, it, last_step


# --------------------------------------------------------------------------- public API


def _failed(reason: str, T, t0, **kw) -> RegistrationResult:
    return RegistrationResult(status="failed", reason=reason, T_mri_to_camera=np.asarray(T, dtype=float),
                              seconds=time.perf_counter() - t0, confidence=0.0, **kw)


def surface_residuals(T: np.ndarray, model_points: np.ndarray, model_normals: np.ndarray, data_points: np.ndarray,
                      model_tree: cKDTree | None = None) -> np.ndarray:
    """Distance (mm) of each data point to the registered model surface.

    Point-to-plane distance to the nearest model point's tangent plane, or the plain
    distance where the data point is off the model's edge (more than 3 mm sideways).
    """
    s = _scale_of(T)
    R = T[:3, :3] / s
    q = ((np.asarray(data_points, dtype=float) - T[:3, 3]) @ R) / s
    tree = model_tree if model_tree is not None else cKDTree(model_points)
    _, j = tree.query(q, k=1)
    delta = (q - model_points[j]) * s
    en = np.abs(np.einsum("ni,ni->n", delta, model_normals[j]))
    full = np.linalg.norm(delta, axis=1)
    side = np.sqrt(np.maximum(full**2 - en**2, 0.0))
    return np.where(side > 3.0, full, en)


def register_surface(
    model_points: np.ndarray,
    model_normals: np.ndarray | None,
    data_points: np.ndarray,
    *,
    T_init: np.ndarray | None = None,
    similarity: bool = False,
    data_pixels: np.ndarray | None = None,
    image_size: tuple[int, int] | None = None,
    K: np.ndarray | None = None,
    options: RegistrationOptions | None = None,
    reconstruction_flags=None,
    context_points: np.ndarray | None = None,
    context_normals: np.ndarray | None = None,
    target_mri: np.ndarray | None = None,
    contact_points: np.ndarray | None = None,
) -> RegistrationResult:
    """Register a pre-op surface (model) to stereo points (data) without landmarks.

    Parameters
    ----------
    model_points, model_normals
        ``(N, 3)`` pre-op prostate surface samples and outward unit normals, patient
        LPS mm.  Normals are estimated when None; inward normals are flipped.
    data_points
        ``(M, 3)`` stereo points in the left camera frame (mm).  Non-finite rows are
        dropped and counted.
    T_init
        Start pose (4x4, LPS → camera).  Default: the RALP view prior rotation with the
        translation from the data (:func:`ralpmr.register.prior.initial_transform`).
        Given or not, a start with the data-derived translation and extra starts
        rotated about the camera axes are tried too.
    similarity
        Also estimate an isotropic scale.
    data_pixels, image_size, K
        Left-image pixels of the data points, the image size ``(w, h)`` and the left
        intrinsics; with pixels or K only the points in the central region
        (``options.central_fraction``) are used.
    options
        :class:`RegistrationOptions`.
    reconstruction_flags
        Quality flags raised by the reconstruction (e.g. ``"image_smeared"``); any
        flag makes the result failed (the pose is still computed, for diagnostics).
    context_points, context_normals
        Optional surfaces of the other pre-op structures (bladder, urethra, neurovascular
        bundles, …; LPS mm, outward normals), moved rigidly with the prostate in a last
        local refinement (``options.context_in_fuzzy`` also puts them in the fuzzy levels).
        They explain the data around the gland — which otherwise acts as structured
        outliers — and fix the roll that a smooth gland alone leaves loose.  Residuals and
        coverage are still reported for the prostate only.
    target_mri
        The point (LPS mm) whose error ``predicted_tre_mm`` predicts: the tumour centroid
        (default: the model's centroid).
    contact_points
        ``(K, 3)`` camera mm: the tissue under the instrument tips in view, where a retraction
        may deform it (:func:`ralpmr.register.confidence.deformation_bias`); None: no instruments.

    Returns
    -------
    RegistrationResult
        ``status`` is ``"failed"`` — never an exception — for too few points,
        mismatched units, no convergence or an implausible residual, coverage or scale.
    """
    t0 = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(name):
        timings[name] = time.perf_counter() - t0 - sum(timings.values())

    opts = options or RegistrationOptions()
    T_fallback = np.eye(4) if T_init is None else np.asarray(T_init, dtype=float)

    m = np.asarray(model_points, dtype=float).reshape(-1, 3)
    d_all = np.asarray(data_points, dtype=float).reshape(-1, 3)
    finite = np.all(np.isfinite(d_all), axis=1)
    n_nan = int((~finite).sum())
    pix = None if data_pixels is None else np.asarray(data_pixels, dtype=float).reshape(-1, 2)
    if pix is not None and len(pix) != len(d_all):
        raise ValueError(f"data_pixels has {len(pix)} rows for {len(d_all)} data points")
    if pix is not None:
        finite &= np.all(np.isfinite(pix), axis=1)
    d = d_all[finite]
    pix = None if pix is None else pix[finite]
    d_front = d[:, 2] > 0
    d, pix = d[d_front], (None if pix is None else pix[d_front])

    if model_normals is None:
        mfin = np.all(np.isfinite(m), axis=1)
        m = m[mfin]
        n = estimate_normals(m)
    else:
        n = np.asarray(model_normals, dtype=float).reshape(-1, 3)
        if len(n) != len(m):
            raise ValueError(f"model_normals has {len(n)} rows for {len(m)} model points")
        mfin = np.all(np.isfinite(m), axis=1) & np.all(np.isfinite(n), axis=1)
        m, n = m[mfin], n[mfin]
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    if len(m) < 50:
        return _failed(f"model has only {len(m)} finite points", T_fallback, t0, n_dropped_nan=n_nan)
    if np.linalg.norm(n.mean(axis=0)) > 0.5:
        # An open patch (normals of a closed surface cancel out): its outward side is
        # the one the camera sees at the start pose.
        R0 = R_LPS_TO_CAMERA_PRIOR if T_init is None else np.asarray(T_init, dtype=float)[:3, :3]
        y0 = m @ R0.T + (0.0 if T_init is None else np.asarray(T_init, dtype=float)[:3, 3])
        if T_init is None:
            y0 = y0 - y0.mean(axis=0) + np.median(d, axis=0)
        if np.mean(np.einsum("ij,ij->i", n @ R0.T, -y0)) < 0:
            log.info("open model surface with normals facing away from the camera; flipping them")
            n = -n
    elif np.mean(np.einsum("ij,ij->i", n, m - m.mean(axis=0))) < 0:
        log.info("model normals point inwards; flipping them")
        n = -n

    region = select_central_region(d, pixels=pix, image_size=image_size, K=K, fraction=opts.central_fraction)
    d_wide = d
    d = d[region]
    n_used = len(d)
    common = dict(n_data_used=n_used, n_dropped_nan=n_nan)
    if n_used < opts.min_data_points:
        return _failed(f"too few data points in the region: {n_used} < {opts.min_data_points}", T_fallback, t0, **common)

    ext_m, ext_d = _robust_extent(m), _robust_extent(d)
    ratio = ext_m / max(ext_d, 1e-12)
    if ratio > opts.max_extent_ratio or ratio < 1.0 / opts.max_extent_ratio:
        hint = " (data looks like metres, model like mm?)" if ratio > 1 else " (model looks like metres, data like mm?)"
        return _failed(f"model and data scales differ: model extent {ext_m:.3g}, data extent {ext_d:.3g} "
                       f"(ratio {ratio:.3g}){hint}", T_fallback, t0, **common)

    rng = np.random.default_rng(opts.seed)
    if len(m) > opts.max_model_points * 4:
        # Dense pre-op samples carry no more information than a 1 mm grid.
        m, n = voxel_downsample(m, 1.0, n)
    footprint = Footprint(d, opts.footprint_cell_mm)
    if context_points is not None and len(context_points):
        cp = np.asarray(context_points, dtype=float).reshape(-1, 3)
        cn = estimate_normals(cp) if context_normals is None else np.asarray(context_normals, dtype=float).reshape(-1, 3)
        ok = np.all(np.isfinite(cp), axis=1) & np.all(np.isfinite(cn), axis=1)
        cp, cn = cp[ok], cn[ok] / np.maximum(np.linalg.norm(cn[ok], axis=1, keepdims=True), 1e-12)
        if len(cp) > opts.max_model_points * 8:
            keep = rng.choice(len(cp), opts.max_model_points * 8, replace=False)
            cp, cn = cp[keep], cn[keep]
    else:
        cp = cn = None

    def level_model(voxel):
        mv, nv = voxel_downsample(m, voxel, n)
        if len(mv) > opts.max_model_points:
            k = rng.choice(len(mv), opts.max_model_points, replace=False)
            mv, nv = mv[k], nv[k]
        w = np.ones(len(mv))
        if cp is not None and opts.context_in_fuzzy:
            cv, cnv = voxel_downsample(cp, voxel, cn)
            if len(cv) > opts.max_model_points:
                k = rng.choice(len(cv), opts.max_model_points, replace=False)
                cv, cnv = cv[k], cnv[k]
            mv, nv = np.concatenate([mv, cv]), np.concatenate([nv, cnv])
            w = np.concatenate([w, np.full(len(cv), opts.context_weight)])
        return mv, nv, w

    # Starts: the given pose, the prior / data-derived translation for its rotation, and rotations of both.
    lap("prepare")
    # A few thousand points of each place the prior as well as all of them.
    sm, sd = max(1, len(m) // 4000), max(1, len(d) // 4000)
    T_prior = initial_transform(m[::sm], n[::sm], d[::sd],
                                None if T_init is None else np.asarray(T_init)[:3, :3] / _scale_of(np.asarray(T_init)))
    base = [T_prior] if T_init is None else [np.asarray(T_init, dtype=float), T_prior]
    pivot = robust_center(d)
    levels_cfg = list(opts.levels)

    def build_level(li):
        voxel, sigma = levels_cfg[li]
        mv, nv, wv = level_model(voxel)
        dv = voxel_downsample(d, voxel)
        cap = opts.max_data_points if li == len(levels_cfg) - 1 else opts.coarse_max_data_points
        if len(dv) > cap:
            dv = dv[rng.choice(len(dv), cap, replace=False)]
        # The scale is freed only at the finest level: on coarse levels it would trade
        # off against the pose before the pose is known.
        return _Level(mv, nv, dv, footprint, sigma, opts, similarity and li == len(levels_cfg) - 1, voxel, wv)

    lap("prior")
    first_level = build_level(0)
    starts: list[np.ndarray] = list(base)
    if len(base) > 1 and (opts.start_angle_deg > 0 or opts.single_base_start):
        # Judged at the coarse level: the rotated starts go around the better base only.
        first_level.evaluate(base[0], need_jacobian=False)
        costs = [first_level.evaluate(T, need_jacobian=False)[0] for T in base]
        first_level.n_vis0 = None
        best = base[int(np.argmin(costs))]
        starts = [best] if opts.single_base_start else list(base)
    else:
        best = base[0]
    if opts.start_angle_deg > 0:
        starts += perturbed_starts(best, pivot, opts.start_angle_deg)[1:]

    diagnostics: dict = {"levels": []}
    candidates = starts
    converged = False
    final_cost = np.inf
    for li, (voxel, sigma) in enumerate(levels_cfg):
        level = first_level if li == 0 else build_level(li)
        mv, dv = level.m, level.d
        # One visible-point normaliser per level, from the first start, so costs compare across starts.
        level.evaluate(candidates[0], need_jacobian=False)
        runs = []
        for T0 in candidates:
            T1, cost, conv, iters, last = _levenberg_marquardt(level, T0, opts.max_iterations, opts.step_tolerance)
            runs.append((cost, T1, conv, iters, last))
        runs.sort(key=lambda r: r[0])
        diagnostics["levels"].append({"voxel_mm": voxel, "sigma_mm": sigma, "n_model": len(mv), "n_data": len(dv),
                                      "starts": len(candidates), "best_cost": float(runs[0][0]),
                                      "iterations": [int(r[3]) for r in runs]})
        if li == 0 and len(runs) > 1:
            diagnostics["coarse_spread"] = _spread(runs, m.mean(axis=0))
        keep = _distinct(runs, opts.n_refine, m.mean(axis=0))
        candidates = [r[1] for r in keep]
        converged, final_cost = keep[0][2], keep[0][0]
        last_step = keep[0][4]
    T_best = candidates[0]
    if not converged and last_step < 0.05:
        converged = True  # the LM ran out of iterations while taking negligible steps
    lap("fuzzy_levels")
    if opts.refine_wide or opts.confidence or (opts.nonrigid and not similarity):
        # Voxel means weighted by their counts carry the information of every stereo
        # point (with 1 mm noise a random subsample leaves the roll loose by several degrees).
        wide, wide_w = voxel_downsample(d_wide, opts.refine_voxel_mm, return_counts=True)
        m_fit, n_fit = voxel_downsample(m, opts.refine_model_voxel_mm, n)
    if opts.refine_wide:
        c_m = m.mean(axis=0)

        def polish(T_from, points, normals, thresholds, max_deg, max_mm):
            # A similarity pose keeps its scale: the rigid part is refined on the scaled model.
            scale = _scale_of(T_from)
            S = make_transform(np.eye(3) * scale, np.zeros(3))
            rigid_from = T_from @ np.linalg.inv(S)
            info: dict = {}
            rigid_ref = refine_point_to_plane(rigid_from, points * scale, normals, wide, thresholds, opts.refine_iterations,
                                              data_weights=wide_w, adaptive_min_mm=opts.refine_adaptive_min_mm,
                                              info=info)
            T_ref = rigid_ref @ S
            change_deg = rotation_angle_deg(rigid_ref[:3, :3], rigid_from[:3, :3])
            change_mm = float(np.linalg.norm(apply_transform(T_ref, c_m) - apply_transform(T_from, c_m)))
            # The fuzzy objective is flat along the roll/slide that the polish pins, so the
            # polish may move along it freely; a move that costs proximity or coverage
            # means the wide data hold other surfaces (or a partial model's rim) that the
            # point-to-plane kernel can't tell apart, and is rejected.
            cost_ratio = float(level.evaluate(T_ref, need_jacobian=False)[0] / max(final_cost, 1e-12))
            accepted = (change_deg <= max_deg and change_mm <= max_mm
                        and cost_ratio <= 1.0 + opts.refine_max_cost_increase)
            return (T_ref if accepted else T_from), {
                "n_data": int(len(wide)), **info, "change_deg": float(change_deg), "change_mm": change_mm,
                "fuzzy_cost_ratio": cost_ratio, "accepted": bool(accepted)}

        T_best, diagnostics["refined_wide"] = polish(T_best, m_fit, n_fit, opts.refine_thresholds_mm,
                                                     opts.refine_max_change_deg, opts.refine_max_change_mm)
        if cp is not None:
            # The context structures (bladder neck, urethra, bundles) explain the data around
            # the gland and pin its roll, but pull a pose that is still far off into wrong
            # minima: they refine the prostate's result, locally.
            c_fit, cn_fit = voxel_downsample(cp, opts.refine_model_voxel_mm, cn)
            T_best, diagnostics["refined_context"] = polish(
                T_best, np.concatenate([m_fit, c_fit]), np.concatenate([n_fit, cn_fit]), opts.refine_thresholds_mm[-1:],
                opts.context_max_change_deg, opts.context_max_change_mm)

    lap("polish")
    prediction = None
    if opts.confidence:
        # The error is predicted for every structure the view holds: the context structures
        # constrain the roll that the gland alone leaves loose.
        conf_m, conf_n = m_fit, n_fit
        if cp is not None:
            c_fit, cn_fit = voxel_downsample(cp, opts.refine_model_voxel_mm, cn)
            conf_m, conf_n = np.concatenate([m_fit, c_fit]), np.concatenate([n_fit, cn_fit])
        scale_b = _scale_of(T_best)
        S_b = make_transform(np.eye(3) * scale_b, np.zeros(3))
        target = m.mean(axis=0) if target_mri is None else np.asarray(target_mri, dtype=float).reshape(3)
        hops = []
        for _ in range(1 + max(0, opts.basin_hops)):
            rigid_b = T_best @ np.linalg.inv(S_b)
            prediction = predict_registration_error(rigid_b, conf_m * scale_b, conf_n, wide, target * scale_b,
                                                    data_spacing_mm=opts.refine_voxel_mm, probe=opts.refine_wide,
                                                    contact_points=contact_points, params=opts.confidence_params)
            best = prediction.pop("best_probe", None)
            if (best is None or best["T"] is None or best["cost_ratio"] > opts.basin_hop_min_gain
                    or len(hops) >= opts.basin_hops):
                break
            # A restart settled on a clearly lower cost: the final pose was a local minimum.
            T_new = best["T"] @ S_b
            hops.append({"cost_ratio": best["cost_ratio"],
                         "change_deg": rotation_angle_deg(T_new[:3, :3], T_best[:3, :3])})
            T_best = T_new
        prediction["basin_hops"] = hops
        lap("confidence")
    nonrigid = None
    if opts.nonrigid and not similarity:
        from .nonrigid import refine_nonrigid

        nonrigid = refine_nonrigid(T_best, m_fit, n_fit, wide, wide_w, n_controls=opts.nonrigid_controls,
                                   width_mm=opts.nonrigid_width_mm, max_displacement_mm=opts.nonrigid_max_displacement_mm,
                                   inlier_threshold_mm=opts.inlier_threshold_mm, seed=opts.seed)
        diagnostics["nonrigid"] = nonrigid.summary(m)
        nonrigid.surface_camera = apply_transform(T_best, nonrigid.deform(m, n))
        nonrigid.normals_camera = n @ T_best[:3, :3].T
        lap("nonrigid")

    # Report on all data used (capped for time) against the full-resolution model.
    mtree = cKDTree(m)
    d_eval = d if len(d) <= 20000 else d[rng.choice(len(d), 20000, replace=False)]
    res = surface_residuals(T_best, m, n, d_eval, mtree)
    s = _scale_of(T_best)
    y = m @ T_best[:3, :3].T + T_best[:3, 3]
    vis = camera_facing(y, n @ (T_best[:3, :3] / s).T, opts.facing_min_cos) & footprint.contains(y)
    if vis.any():
        dist_cov, _ = cKDTree(d_eval).query(y[vis], k=1)
        coverage = float(np.mean(dist_cov < opts.inlier_threshold_mm))
    else:
        coverage = 0.0
    result = RegistrationResult(
        status="ok", reason="", T_mri_to_camera=T_best,
        **residual_summary(res, opts.inlier_threshold_mm), coverage=coverage, residuals_mm=res.astype(np.float32),
        scale=s, n_starts=len(starts), converged=bool(converged), n_data_used=n_used, n_dropped_nan=n_nan,
        extras={**diagnostics, "final_cost": float(final_cost), "n_visible_model": int(vis.sum())},
        nonrigid=nonrigid,
    )
    reasons = []
    if prediction is not None:
        cp_ = opts.confidence_params
        result.confidence = prediction["confidence"]
        result.predicted_tre_mm = prediction["predicted_tre_mm"]
        result.predicted_rotation_deg = prediction["predicted_rotation_deg"]
        result.extras["confidence"] = {k: v for k, v in prediction.items()
                                       if k not in ("confidence", "predicted_tre_mm", "predicted_rotation_deg")}
        if not result.predicted_tre_mm <= cp_.max_predicted_tre_mm:
            reasons.append(f"predicted tumour error {result.predicted_tre_mm:.1f} mm > {cp_.max_predicted_tre_mm:g} mm"
                           + (" (distinct minima of similar cost)" if prediction.get("ambiguity_tre_mm", 0)
                              >= prediction.get("covariance_tre_mm", 0) else " (pose poorly constrained)"))
        elif (prediction.get("deformation_rotation_deg", 0.0) > 1.0
              and not result.predicted_rotation_deg <= cp_.max_predicted_rotation_deg):
            # The fit may have absorbed a retraction under an instrument by turning the model.
            reasons.append(f"gland deformed under an instrument: rigid pose unreliable (predicted rotation "
                           f"error {result.predicted_rotation_deg:.1f}° > {cp_.max_predicted_rotation_deg:g}°)")
        elif not (prediction.get("ambiguity_rotation_deg", 0.0) <= cp_.max_predicted_rotation_deg
                  and prediction.get("covariance_rotation_deg", 0.0) <= cp_.max_covariance_rotation_deg):
            ambiguous = prediction.get("ambiguity_rotation_deg", 0.0) > cp_.max_predicted_rotation_deg
            limit = cp_.max_predicted_rotation_deg if ambiguous else cp_.max_covariance_rotation_deg
            reasons.append(f"predicted rotation error {result.predicted_rotation_deg:.1f}° > {limit:g}°"
                           + (" (ambiguous fit: distinct minima of similar cost)" if ambiguous
                              else " (pose poorly constrained)"))
    flags = [str(f) for f in (reconstruction_flags or [])]
    if flags:
        reasons.append("reconstruction flagged: " + ", ".join(flags))
    if not converged:
        reasons.append("optimisation did not converge")
    if not np.isfinite(result.mean_residual_mm) or result.mean_residual_mm > opts.max_mean_residual_mm:
        reasons.append(f"mean residual {result.mean_residual_mm:.2f} mm > {opts.max_mean_residual_mm} mm")
    if result.inlier_fraction < opts.min_inlier_fraction:
        reasons.append(f"inlier fraction {result.inlier_fraction:.2f} < {opts.min_inlier_fraction}")
    if coverage < opts.min_coverage:
        reasons.append(f"coverage {coverage:.2f} < {opts.min_coverage}")
    prior_dev = rotation_angle_deg(T_best[:3, :3] / s, R_LPS_TO_CAMERA_PRIOR)
    result.extras["rotation_from_view_prior_deg"] = prior_dev
    if prior_dev > opts.max_prior_deviation_deg:
        reasons.append(f"rotation {prior_dev:.0f}° away from the RALP view prior (> {opts.max_prior_deviation_deg:.0f}°)")
    if similarity and not (opts.scale_limits[0] <= s <= opts.scale_limits[1]):
        reasons.append(f"scale {s:.3f} outside {opts.scale_limits}")
    if reasons:
        result.status, result.reason = "failed", "; ".join(reasons)
    timings["report"] = time.perf_counter() - t0 - sum(timings.values())
    result.extras["timings_s"] = {k: round(v, 4) for k, v in timings.items()}
    result.seconds = time.perf_counter() - t0
    return result


def _pose_distance(Ta, Tb, point) -> tuple[float, float]:
    from .prior import transform_errors

    return transform_errors(Ta, Tb, point)


def _distinct(runs, n_keep: int, center_mri) -> list:
    """The best *n_keep* runs whose poses differ (> 1° or > 1 mm), best first."""
    kept = []
    for r in runs:
        if all(max(_pose_distance(r[1], k[1], center_mri)) > 1.0 for k in kept):
            kept.append(r)
        if len(kept) >= n_keep:
            break
    return kept


def _spread(runs, center_mri) -> dict:
    best = runs[0]
    rot = [(_pose_distance(r[1], best[1], center_mri)) for r in runs[1:]]
    return {"cost_ratio_second": float(runs[1][0] / max(best[0], 1e-12)),
            "max_rotation_deg": float(max(a for a, _ in rot)), "max_translation_mm": float(max(b for _, b in rot))}


def register_case_to_points(case, points_path, calib_path, similarity: bool = False, reconstruction_flags=None,
                            options: RegistrationOptions | None = None, use_context: bool = False,
                            nonrigid_ply: str | Path | None = None) -> dict:
    """Register the case's pre-op prostate (``preop/points/prostate.ply``) to a points PLY.

    Parameters
    ----------
    case
        A :class:`ralpmr.case.Case` (or its path).
    points_path
        Stereo points in the left camera frame (mm), as ``ralpmr reconstruct`` writes them.
    calib_path
        Stereo calibration; its left K selects the central image region (the PLY has no pixels).
    similarity, reconstruction_flags, options
        As for :func:`register_surface`.  When *reconstruction_flags* is None, the
        ``warnings`` of a ``reconstruction.json`` next to the points file are used.
    use_context
        Also fit the other pre-op structures' points (bladder, urethra, bundles, …) as
        context, in a last local refinement.  Off by default: in the benchmark it halves
        the rotation error but not the tumour TRE, at ~0.1 s more (see
        ``docs/registration.md``); ``ralpmr capture`` registers the prostate alone too.
    nonrigid_ply
        Where to write the non-rigidly refined prostate surface (left camera frame), when
        ``options.nonrigid`` produced one.

    Returns
    -------
    dict
        :meth:`RegistrationResult.to_dict`, plus the inputs used.

    Raises
    ------
    RalpmrError
        When a file is missing or unreadable (one line naming it).
    """
    from ..case import Case, open_case
    from ..errors import InputDataError
    from ..io.calibration import load_calibration
    from ..io.ply import read_ply

    if not isinstance(case, Case):
        case = open_case(case, need=("preop",))
    model_path = Path(case.preop_dir) / "points" / "prostate.ply"
    if not model_path.is_file():
        raise InputDataError(f"no pre-op prostate points: run `ralpmr preop {case.root}` first", path=model_path)
    points_path = Path(points_path)
    if not points_path.is_file():
        raise InputDataError("no such points file", path=points_path)
    if reconstruction_flags is None:
        reconstruction_flags = _sibling_reconstruction_warnings(points_path)
    model = read_ply(model_path)
    data = read_ply(points_path)
    if len(model["vertices"]) == 0:
        raise InputDataError("the pre-op prostate point cloud is empty", path=model_path)
    calib = load_calibration(calib_path)
    ctx_p, ctx_n, ctx_used = [], [], []
    for organ in CONTEXT_ORGANS if use_context else ():
        f = Path(case.preop_dir) / "points" / f"{organ}.ply"
        if not f.is_file():
            continue
        c = read_ply(f)
        if len(c["vertices"]) and c.get("normals") is not None:
            ctx_p.append(c["vertices"])
            ctx_n.append(c["normals"])
            ctx_used.append(organ)
    result = register_surface(
        model["vertices"], model.get("normals"), data["vertices"], similarity=similarity,
        K=calib.left.K, image_size=calib.image_size, options=options, reconstruction_flags=reconstruction_flags,
        context_points=np.concatenate(ctx_p) if ctx_p else None,
        context_normals=np.concatenate(ctx_n) if ctx_n else None,
    )
    if result.ok:
        log.info("registered in %.2f s: mean residual %.2f mm, coverage %.2f", result.seconds,
                 result.mean_residual_mm, result.coverage)
    else:
        log.warning("registration failed: %s", result.reason)
    out = result.to_dict()
    out["inputs"] = {"model": str(model_path), "points": str(points_path), "calibration": str(calib_path),
                     "context_organs": ctx_used}
    if nonrigid_ply is not None and result.nonrigid is not None and result.nonrigid.surface_camera is not None:
        from ..io.ply import write_ply

        write_ply(nonrigid_ply, result.nonrigid.surface_camera, normals=result.nonrigid.normals_camera,
                  comments=["ralpmr non-rigidly refined prostate surface, left camera frame, mm"])
        out["nonrigid"]["surface"] = str(nonrigid_ply)
    return out


def _sibling_reconstruction_warnings(points_path: Path) -> list[str]:
    """``warnings`` of the ``reconstruction.json`` that ``ralpmr reconstruct`` writes beside ``points.ply``."""
    import json

    f = Path(points_path).with_name("reconstruction.json")
    if not f.is_file():
        return []
    try:
        warnings = json.loads(f.read_text()).get("warnings") or []
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        log.warning("%s: unreadable; ignoring its quality flags", f)
        return []
    return [str(w) for w in warnings]
