"""Small non-rigid refinement after the rigid registration: a smooth normal displacement field.

The surface moves along its normals by ``u(x) = clip(Σ_c a_c exp(−|x − c|² / 2w²), ±u_max)`` on farthest-point
control points (LPS mm), fitted by Tukey-weighted ridge least squares to the point-to-plane residuals, re-paired a
few times; the rigid transform is never changed (``docs/registration.md``, "Non-rigid refinement").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ._step import tukey_weights
from .options import NonRigidOptions

#: The field's ridge weight relative to the normal equations' mean diagonal, Tukey width (mm) and re-pairings.
RIDGE = 0.05
KERNEL_MM = 2.0
PAIRINGS = 4


@dataclass
class NonRigidResult:
    """A normal displacement field on the model (LPS mm) and the paired data's mean inlier residual before and after.

    *surface_camera*, *normals_camera*: the deformed surface in the left camera (mm), when the registration fills it.
    """

    control_points: np.ndarray
    weights: np.ndarray
    width_mm: float
    max_displacement_mm: float
    mean_residual_before_mm: float
    mean_residual_after_mm: float
    n_data: int
    surface_camera: np.ndarray | None = None
    normals_camera: np.ndarray | None = None

    def displacement_at(self, points_mri: np.ndarray) -> np.ndarray:
        """Displacement (mm, along the outward normal) at model points (LPS mm)."""
        phi = _basis(np.asarray(points_mri, dtype=float), self.control_points, self.width_mm)
        return np.clip(phi @ self.weights, -self.max_displacement_mm, self.max_displacement_mm)

    def deform(self, points_mri: np.ndarray, normals_mri: np.ndarray) -> np.ndarray:
        """The deformed model points, in LPS mm."""
        p = np.asarray(points_mri, dtype=float)
        return p + self.displacement_at(p)[:, None] * np.asarray(normals_mri, dtype=float)

    def summary(self, points_mri: np.ndarray) -> dict:
        """JSON-ready figures, with the displacement statistics over the model points *points_mri*."""
        u = np.abs(self.displacement_at(points_mri))
        return {
            "n_controls": int(len(self.control_points)),
            "width_mm": float(self.width_mm),
            "max_displacement_bound_mm": float(self.max_displacement_mm),
            "mean_residual_before_mm": float(self.mean_residual_before_mm),
            "mean_residual_after_mm": float(self.mean_residual_after_mm),
            "n_data": int(self.n_data),
            "mean_displacement_mm": float(u.mean()),
            "p95_displacement_mm": float(np.percentile(u, 95)),
            "max_displacement_mm": float(u.max()),
        }


def farthest_point_sample(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """Indices of *n* points spread evenly over *points* (greedy farthest-point sampling)."""
    p = np.asarray(points, dtype=float)
    n = int(min(n, len(p)))
    if n <= 0:
        return np.zeros(0, dtype=int)
    idx = np.empty(n, dtype=int)
    idx[0] = int(np.random.default_rng(seed).integers(len(p)))
    d2 = np.sum((p - p[idx[0]]) ** 2, axis=1)
    for k in range(1, n):
        idx[k] = int(np.argmax(d2))
        d2 = np.minimum(d2, np.sum((p - p[idx[k]]) ** 2, axis=1))
    return idx


def _basis(points: np.ndarray, centres: np.ndarray, width: float) -> np.ndarray:
    """Gaussian basis functions of *width* at *centres*, evaluated at *points* → (N, C)."""
    d2 = np.sum((points[:, None, :] - centres[None, :, :]) ** 2, axis=2)
    return np.exp(-d2 / (2.0 * width * width))


def _pair(T, model, normals, data, bound):
    """Signed point-to-plane residuals of the data paired with the nearest camera-facing model point."""
    R, t = T[:3, :3], T[:3, 3]
    q = (data - t) @ R
    dist, j = cKDTree(model).query(q, k=1, distance_upper_bound=bound)
    ok = np.flatnonzero(np.isfinite(dist))
    j = j[ok]
    y = model[j] @ R.T + t
    facing = np.einsum("ij,ij->i", normals[j] @ R.T, -y) > 0.0
    ok, j = ok[facing], j[facing]
    r = np.einsum("ij,ij->i", q[ok] - model[j], normals[j])
    return ok, j, r


def _mean_inlier(r: np.ndarray, w: np.ndarray, threshold_mm: float) -> float:
    """Weighted mean absolute residual under *threshold_mm* (NaN when none is)."""
    inl = np.abs(r) < threshold_mm
    return float(np.average(np.abs(r[inl]), weights=w[inl])) if inl.any() else float("nan")


def _fit_normal_field(T, m, n, d, w_data, phi_model, bound, max_displacement_mm) -> tuple[np.ndarray, np.ndarray]:
    """Iteratively re-paired, Tukey-weighted ridge fit of the basis weights: (weights, displacement)."""
    a = np.zeros(phi_model.shape[1])
    u = np.zeros(len(m))
    for _ in range(PAIRINGS):
        deformed = m + u[:, None] * n
        ok, j, r = _pair(T, deformed, n, d, bound)
        if len(ok) < 20:
            break
        w = tukey_weights(r, KERNEL_MM) * w_data[ok]
        target = u[j] + r  # the displacement that would put each paired model point on its data point
        P = phi_model[j]
        A = (P * w[:, None]).T @ P
        lam = RIDGE * max(float(np.trace(A)) / phi_model.shape[1], 1e-9)
        a = np.linalg.solve(A + lam * np.eye(phi_model.shape[1]), (P * w[:, None]).T @ target)
        u = np.clip(phi_model @ a, -max_displacement_mm, max_displacement_mm)
    return a, u


def refine_nonrigid(
    T: np.ndarray,
    model_points: np.ndarray,
    model_normals: np.ndarray,
    data_points: np.ndarray,
    data_weights: np.ndarray | None = None,
    *,
    options: NonRigidOptions | None = None,
    inlier_threshold_mm: float = 3.0,
    seed: int = 0,
) -> NonRigidResult:
    """Fit a smooth normal displacement of the model to the data, the rigid pose *T* held fixed.

    Parameters
    ----------
    T, model_points, model_normals
        Rigid ``T_mri_to_camera``; ``(N, 3)`` model surface and outward unit normals, LPS mm (~1 mm sampling).
    data_points, data_weights
        ``(M, 3)`` stereo points (left camera mm) and optional weights (voxel counts).
    options, inlier_threshold_mm, seed
        The field's :class:`~.options.NonRigidOptions` (``enabled`` is the caller's); the residual under which a
        point counts in the before/after figures; the seed of the first control point.
    """
    no = options or NonRigidOptions()
    T = np.asarray(T, dtype=float)
    if abs(np.linalg.det(T[:3, :3]) - 1.0) > 1e-3:
        raise ValueError("refine_nonrigid needs a rigid T_mri_to_camera (no scale)")
    m, n, d = (np.asarray(a, dtype=float) for a in (model_points, model_normals, data_points))
    w_data = np.ones(len(d)) if data_weights is None else np.asarray(data_weights, dtype=float)
    centres = m[farthest_point_sample(m, no.controls, seed)]
    phi_model = _basis(m, centres, no.width_mm)
    bound = 1.5 * max(KERNEL_MM, inlier_threshold_mm)
    ok, j, r = _pair(T, m, n, d, bound)
    before = _mean_inlier(r, w_data[ok], inlier_threshold_mm)
    a, u = _fit_normal_field(T, m, n, d, w_data, phi_model, bound, no.max_displacement_mm)
    ok, j, r = _pair(T, m + u[:, None] * n, n, d, bound)
    after = _mean_inlier(r, w_data[ok], inlier_threshold_mm)
    return NonRigidResult(centres, a, float(no.width_mm), float(no.max_displacement_mm), before, after, int(len(ok)))
