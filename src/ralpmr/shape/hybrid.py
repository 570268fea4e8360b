"""The hybrid shape model: an extended superquadric plus an RBF residual (equations 1–4).

Fitting (:func:`fit_hybrid`):

1. *Pose*: centre the contour points on the area-weighted centroid of their
   polygons and rotate them onto their principal axes (z = longest).  The pose
   is part of the model (6 parameters).
2. *ESQ*: nonlinear least squares (``scipy.optimize.least_squares``) of the
   radial residual ``ρ - r_ESQ(u)`` over the spline knot values
   (:mod:`ralpmr.shape.esq`).
3. *RBF*: weights of ``G`` so that ``r_ESQ(u) (1 - G(u)) = ρ``, i.e. ``G ≈ 1 - ρ / r_ESQ``,
   level by level (:mod:`ralpmr.shape.rbf`).

Reconstruction (:meth:`HybridModel.reconstruct`) maps the vertices ``D`` of a
geodesic dome to ``S = D / F(D)^(ε1/2) · (1 - G(D))`` (equation 4) and keeps the
dome's triangles, so the mesh is closed and its vertices are near-uniform in
angle; the dome frequency sets the resolution.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from .esq import ESQBasis, ESQLayout
from .icosphere import dome_vertex_count, geodesic_dome
from .rbf import RBFResidual, fit_rbf

POSE_PARAMS = 6
MIN_RADIUS_FRACTION = 0.05


def polygon_area_centroid(contours: list[np.ndarray]) -> tuple[float, np.ndarray]:
    """Total area and area-weighted centroid of planar polygons ``(N_i, 3)`` (fan triangulation)."""
    total, moment = 0.0, np.zeros(3)
    for c in contours:
        c = np.asarray(c, float)
        if len(c) < 3:
            continue
        o = c.mean(axis=0)
        p, q = c - o, np.roll(c, -1, axis=0) - o
        cross = 0.5 * np.cross(p, q)
        normal = cross.sum(axis=0)
        nn = np.linalg.norm(normal)
        if nn < 1e-12:
            continue
        areas = cross @ (normal / nn)  # signed, so concave polygons come out right
        cents = o + (p + q) / 3.0
        total += float(abs(areas.sum()))
        moment += (areas[:, None] * cents).sum(axis=0) * np.sign(areas.sum())
    if total <= 0:
        pts = np.vstack(contours)
        return 0.0, pts.mean(axis=0)
    return total, moment / total


def principal_pose(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Rotation (3×3, det +1) whose columns are the principal axes, the longest last (model z)."""
    q = np.asarray(points, float) - centre
    cov = q.T @ q / len(q)
    evals, evecs = np.linalg.eigh(cov)  # ascending: z = longest
    rot = evecs.copy()
    for k in range(3):  # deterministic signs: largest component positive
        if rot[np.argmax(np.abs(rot[:, k])), k] < 0:
            rot[:, k] *= -1
    if np.linalg.det(rot) < 0:
        rot[:, 0] *= -1
    return rot


@dataclass
class HybridModel:
    """A fitted ESQ + RBF model.

    Attributes
    ----------
    centre, rotation
        Pose: ``x_world = rotation @ x_model + centre`` (world = patient LPS mm).
    layout, theta
        ESQ spline layout and knot values.
    rbf
        The RBF residual (empty for an ESQ-only model).
    info
        Fit diagnostics (seconds, iterations, residual statistics).
    """

    centre: np.ndarray
    rotation: np.ndarray
    layout: ESQLayout
    theta: np.ndarray
    rbf: RBFResidual = field(default_factory=RBFResidual)
    info: dict = field(default_factory=dict)

    @property
    def n_params(self) -> int:
        """Pose (6) + ESQ knot values + RBF weights."""
        return POSE_PARAMS + self.layout.n_params + self.rbf.n_params

    def to_model(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, float) - self.centre) @ self.rotation

    def to_world(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, float) @ self.rotation.T + self.centre

    def esq_radius(self, u: np.ndarray) -> np.ndarray:
        """ESQ radius ``F(u)^(-ε1/2)`` along model-frame unit directions *u*."""
        return ESQBasis(u, self.layout).radius(self.theta)

    def radius(self, u: np.ndarray) -> np.ndarray:
        """Model radius ``r_ESQ(u) (1 - G(u))`` along model-frame unit directions *u*."""
        u = np.asarray(u, float)
        u = u / np.linalg.norm(u, axis=1, keepdims=True)
        scale = np.maximum(1.0 - self.rbf(u), MIN_RADIUS_FRACTION)
        return self.esq_radius(u) * scale

    def implicit(self, points: np.ndarray) -> np.ndarray:
        """``F^(ε1/2) + G`` at world points (equation 1: 1 on the surface, < 1 inside)."""
        p = self.to_model(points)
        rho = np.linalg.norm(p, axis=1)
        u = np.where(rho[:, None] > 0, p / np.maximum(rho, 1e-12)[:, None], [[0, 0, 1.0]])
        return rho / self.esq_radius(u) + self.rbf(u)

    def reconstruct(self, frequency: int = 32) -> tuple[np.ndarray, np.ndarray]:
        """Closed triangle mesh (world mm): vertices ``(10 f² + 2, 3)``, outward faces ``(20 f², 3)``."""
        d, faces = geodesic_dome(frequency)
        s = d * self.radius(d)[:, None]
        return self.to_world(s), faces

    def to_dict(self) -> dict:
        return {
            "centre": self.centre.tolist(),
            "rotation": self.rotation.tolist(),
            "lat_knots": self.layout.lat_knots,
            "lon_knots": self.layout.lon_knots,
            "theta": self.theta.tolist(),
            "rbf": self.rbf.to_dict(),
            "n_params": self.n_params,
        }

    @classmethod
    def from_dict(cls, d: dict) -> HybridModel:
        return cls(
            centre=np.asarray(d["centre"], float),
            rotation=np.asarray(d["rotation"], float),
            layout=ESQLayout(int(d["lat_knots"]), int(d["lon_knots"])),
            theta=np.asarray(d["theta"], float),
            rbf=RBFResidual.from_dict(d.get("rbf", {})),
        )


def rbf_frequencies_for_budget(max_params: int, esq_params: int, ladder=(1, 2, 3, 4, 5, 6, 8)) -> tuple[int, ...]:
    """The longest prefix of a doubling hierarchy (1, 2, 4, …, else finer steps) that fits *max_params*."""
    budget = max_params - POSE_PARAMS - esq_params
    best: tuple[int, ...] = ()
    # prefer nested doubling levels, then fill with the largest single extra level that fits
    chain: list[int] = []
    for f in (1, 2, 4, 8, 16):
        if sum(dome_vertex_count(x) for x in chain + [f]) <= budget:
            chain.append(f)
        else:
            break
    best = tuple(chain)
    used = sum(dome_vertex_count(x) for x in best)
    extra = [f for f in ladder if f > (best[-1] if best else 0) and used + dome_vertex_count(f) <= budget]
    if extra:
        best = best + (max(extra),)
    return best


def fit_hybrid(
    contours: list[np.ndarray],
    *,
    lat_knots: int = 5,
    lon_knots: int = 6,
    rbf_frequencies: tuple[int, ...] | None = (1, 2, 4),
    max_params: int | None = None,
    ridge: float = 1e-3,
    width_factor: float = 1.0,
    max_fit_points: int = 4000,
    max_esq_points: int = 1500,
    esq_max_nfev: int = 60,
    seed: int = 0,
) -> HybridModel:
    """Fit the hybrid ESQ + RBF model to organ contours.

    Parameters
    ----------
    contours
        Closed planar contours, each ``(N_i, 3)`` world (LPS) mm.
    lat_knots, lon_knots
        Spline knots over latitude and (periodic) longitude of the ESQ fields.
    rbf_frequencies
        Dome frequency of each RBF level; ``()`` or None gives the ESQ-only model.
    max_params
        If given, overrides *rbf_frequencies* with the finest hierarchy whose total
        parameter count (pose + ESQ + RBF) stays within it.
    ridge, width_factor
        RBF regularisation and Gaussian width (see :func:`ralpmr.shape.rbf.fit_rbf`).
    max_fit_points
        Contour points used in the fit (evenly subsampled beyond this).
    max_esq_points, esq_max_nfev
        Subsample and evaluation budget of the nonlinear ESQ stage.
    seed
        Subsampling seed.

    Returns
    -------
    HybridModel
    """
    from threadpoolctl import threadpool_limits  # a dependency of scikit-learn

    # Small dense problems: multi-threaded BLAS only adds contention (10× slower on a busy 2-core box).
    with threadpool_limits(1):
        return _fit_hybrid(
            contours,
            lat_knots=lat_knots,
            lon_knots=lon_knots,
            rbf_frequencies=rbf_frequencies,
            max_params=max_params,
            ridge=ridge,
            width_factor=width_factor,
            max_fit_points=max_fit_points,
            max_esq_points=max_esq_points,
            esq_max_nfev=esq_max_nfev,
            seed=seed,
        )


def _fit_hybrid(
    contours,
    *,
    lat_knots,
    lon_knots,
    rbf_frequencies,
    max_params,
    ridge,
    width_factor,
    max_fit_points,
    max_esq_points,
    esq_max_nfev,
    seed,
) -> HybridModel:
    t0 = time.perf_counter()
    pts = np.vstack([np.asarray(c, float) for c in contours if len(c)])
    if len(pts) < 12:
        raise ValueError(f"too few contour points to fit a shape ({len(pts)})")
    _, centre = polygon_area_centroid(contours)
    rotation = principal_pose(pts, centre)
    rng = np.random.default_rng(seed)
    if len(pts) > max_fit_points:
        idx = rng.choice(len(pts), max_fit_points, replace=False)
        pts = pts[np.sort(idx)]
    layout = ESQLayout(lat_knots, lon_knots)
    if max_params is not None:
        rbf_frequencies = rbf_frequencies_for_budget(max_params, layout.n_params)
    q = (pts - centre) @ rotation
    rho = np.linalg.norm(q, axis=1)
    ok = rho > 1e-6
    q, rho = q[ok], rho[ok]
    u = q / rho[:, None]
    # The ESQ is smooth and global: a subsample fixes it as well as all points, at a fraction of the cost.
    sub = np.arange(len(u)) if len(u) <= max_esq_points else np.sort(rng.choice(len(u), max_esq_points, replace=False))
    basis = ESQBasis(u[sub], layout)
    rho_sub = rho[sub]
    ext = np.percentile(np.abs(q), 98, axis=0)
    theta0 = layout.initial(*np.maximum(ext, 1e-3))
    scale = float(np.median(rho))

    def residual(theta):
        return (basis.radius(theta) - rho_sub) / scale

    def jacobian(theta):
        log_r, jac = basis.log_radius_and_jacobian(theta)
        return (np.exp(log_r) / scale)[:, None] * jac

    # Levenberg–Marquardt needs at least as many residuals as unknowns; tiny lesions may have fewer points.
    method = "lm" if len(rho_sub) >= layout.n_params else "trf"
    sol = least_squares(
        residual, theta0, jac=jacobian, method=method, x_scale="jac", max_nfev=esq_max_nfev, xtol=1e-6, ftol=1e-5
    )
    theta = sol.x
    t_esq = time.perf_counter() - t0
    r_esq = ESQBasis(u, layout).radius(theta)
    rbf = RBFResidual()
    if rbf_frequencies:
        rbf = fit_rbf(u, 1.0 - rho / r_esq, tuple(rbf_frequencies), ridge=ridge, width_factor=width_factor)
    model = HybridModel(centre=centre, rotation=rotation, layout=layout, theta=theta, rbf=rbf)
    r_model = model.radius(u)
    model.info = {
        "esq_seconds": t_esq,
        "seconds": time.perf_counter() - t0,
        "esq_nfev": int(sol.nfev),
        "esq_radial_rms_mm": float(np.sqrt(np.mean((r_esq - rho) ** 2))),
        "radial_rms_mm": float(np.sqrt(np.mean((r_model - rho) ** 2))),
        "rbf_frequencies": list(rbf_frequencies or ()),
        "n_fit_points": int(len(rho)),
    }
    return model
