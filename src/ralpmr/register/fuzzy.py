"""Landmark-free surface registration with fuzzy correspondences (proximity + coverage; ``docs/registration.md``).

After Kolagunda et al. (arXiv 1702.05664), the method of the RALP mixed-reality paper: every point is softly
matched to its neighbours on the other shape, and the bounded Welsch objective (:mod:`._objective`) rewards data
near the model and camera-facing model points with data near them.  :func:`register_surface` runs prepare, start,
the coarse-to-fine fuzzy levels (LM), the point-to-plane polish, the confidence and the gate.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np

from ..transforms import apply_transform, transform_scale
from ._cloud import FitSurface, ModelIndex, surface_residuals, voxel_downsample
from ._gate import confidence_stage, gate, report
from ._objective import Level
from ._polish import gated_polish
from ._prepare import ModelMemo, Problem, prepare, read_only
from ._solver import levenberg_marquardt
from .nonrigid import refine_nonrigid
from .options import RegistrationOptions
from .prior import initial_transform
from .result import RegistrationResult

#: Pre-op structures used as context around the prostate when their points exist
#: (the rectum lies behind the gland and the tumour inside it: neither is seen).
CONTEXT_ORGANS = ("bladder", "seminal_vesicles", "urethra", "nvb_left", "nvb_right")


def build_level(prob: Problem, li: int, opts: RegistrationOptions, similarity: bool) -> Level:
    """Level *li* of the schedule: subsampled model and central data, neighbour grids."""
    sch = opts.schedule
    voxel, sigma = sch.levels[li]
    mv, nv = voxel_downsample(prob.m, voxel, prob.n)
    if len(mv) > sch.max_model_points:
        k = prob.rng.choice(len(mv), sch.max_model_points, replace=False)
        mv, nv = mv[k], nv[k]
    dv = voxel_downsample(prob.d, voxel)
    if len(dv) > sch.max_data_points:
        dv = dv[prob.rng.choice(len(dv), sch.max_data_points, replace=False)]
    # the scale is freed at the finest level only: before the pose is known it trades off against it
    return Level(mv, nv, dv, prob.footprint, voxel, sigma, opts, similarity=similarity and li == len(sch.levels) - 1)


def start_poses(prob: Problem, T_init) -> list[np.ndarray]:
    """The base starts: the given pose (if any) and the prior rotation with the data-derived translation."""
    # A few thousand points of each place the prior as well as all of them.
    m, n, d = prob.m, prob.n, prob.d
    sm, sd = max(1, len(m) // 4000), max(1, len(d) // 4000)
    R_init = None if T_init is None else np.asarray(T_init)[:3, :3] / transform_scale(T_init)
    T_prior = initial_transform(m[::sm], n[::sm], d[::sd], R_init)
    return [T_prior] if T_init is None else [np.asarray(T_init, dtype=float), T_prior]


@dataclass
class FuzzyFit:
    """Outcome of the fuzzy levels: the best pose, its cost on the finest level and that cost at any pose."""

    T: np.ndarray
    cost: float
    converged: bool
    fuzzy_cost: Callable[[np.ndarray], float]  # (with the level's normaliser)
    diagnostics: dict


def coarse_to_fine(prob: Problem, base: list[np.ndarray], opts: RegistrationOptions, similarity: bool) -> FuzzyFit:
    """LM on each fuzzy level, from the base start of lowest cost on the coarse level, each level's pose the next's
    start (one start: the rotated extra starts bought nothing, ``docs/registration.md``)."""
    sch = opts.schedule
    diagnostics: dict = {"levels": []}
    T = base[0]
    for li, (voxel, sigma) in enumerate(sch.levels):
        level = build_level(prob, li, opts, similarity)
        if li == 0 and len(base) > 1:
            # judged with one normaliser, so that the costs compare
            n_vis0 = level.visible_weight(base[0])
            T = base[int(np.argmin([level.terms(T0, n_vis0).cost for T0 in base]))]
        # one visible-point normaliser per level, from its start
        n_vis0 = level.visible_weight(T)
        terms = partial(level.terms, n_vis0=n_vis0)
        tolerance = sch.step_tolerance if li == len(sch.levels) - 1 else sch.coarse_step_tolerance
        T, cost, converged, iterations, last_step = levenberg_marquardt(
            terms, level.linearise, T, sch.max_iterations, tolerance
        )
        diagnostics["levels"].append(
            {
                "voxel_mm": voxel,
                "sigma_mm": sigma,
                "n_model": len(level.m),
                "n_data": len(level.d),
                "starts": 1,
                "best_cost": float(cost),
                "iterations": [int(iterations)],
            }
        )
    converged = converged or last_step < 0.05  # (out of iterations while taking negligible steps)
    return FuzzyFit(T, float(cost), bool(converged), lambda T_other: terms(T_other).cost, diagnostics)


def fit_structures(m, n, cp, cn, opts: RegistrationOptions, memo: ModelMemo) -> tuple[FitSurface, FitSurface]:
    """The prostate and the prostate with the context (the prostate alone without), at the polish's resolution.

    Shared by the polish, the context stage and every prediction; pre-op only, so built once per pre-op in *memo*.
    """
    po = opts.polish
    kernel = opts.confidence.kernel_mm
    reaches = (1.5 * max(max(po.thresholds_mm), kernel), 1.5 * max(po.thresholds_mm[-1], kernel))

    def build():
        m_fit, n_fit = read_only(*voxel_downsample(m, po.model_voxel_mm, n))
        surfaces = [FitSurface(m_fit, n_fit, ModelIndex(m_fit, reaches[0]))]
        if cp is not None:
            c_fit, cn_fit = voxel_downsample(cp, po.model_voxel_mm, cn)
            both = read_only(np.concatenate([m_fit, c_fit]), np.concatenate([n_fit, cn_fit]))
            surfaces.append(FitSurface(*both, ModelIndex(both[0], reaches[1])))
        return surfaces

    built = memo.get(("structures", po.model_voxel_mm, reaches), (m, n, cp, cn), build)
    return built[0], built[-1]


def polish_stage(
    fit: FuzzyFit, prob: Problem, wide, wide_w, prostate, structures, opts: RegistrationOptions, contour=None
) -> tuple[np.ndarray, np.ndarray | None]:
    """The point-to-plane polish of the fuzzy result on all the front data, then the context stage.

    *prostate*, *structures*: :func:`fit_structures`'s; *contour*: a :class:`~._contour.ContourTerm` or None.
    Returns the pose and, when the last stage was rejected, where it went (an alternative minimum).
    """
    po, co = opts.polish, opts.context
    if not po.enabled:
        return fit.T, None
    stages = {"refined_wide": (prostate, po)}
    if prob.cp is not None:
        # the context pins the gland's roll but pulls a pose still far off into wrong minima: locally only
        local = replace(
            po, thresholds_mm=po.thresholds_mm[-1:], max_change_deg=co.max_change_deg, max_change_mm=co.max_change_mm
        )
        stages["refined_context"] = (structures, local)
    T_best, centre, rejected = fit.T, prob.m.mean(axis=0), None
    for key, (surface, stage) in stages.items():
        T_best, fit.diagnostics[key], rejected = gated_polish(
            T_best, surface, wide, wide_w, stage, fit.fuzzy_cost, fit.cost, centre, contour
        )
    return T_best, rejected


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
    memo: ModelMemo | None = None,
    contour=None,
) -> RegistrationResult:
    """Register a pre-op surface (model) to stereo points (data) without landmarks.

    Parameters
    ----------
    model_points, model_normals
        ``(N, 3)`` pre-op prostate surface and outward unit normals, LPS mm (estimated when None, flipped when inward).
    data_points
        ``(M, 3)`` stereo points, left camera mm (non-finite rows dropped and counted).
    T_init, similarity
        Start pose (default: the RALP view prior with the data's translation); also fit a scale.
    data_pixels, image_size, K
        Left-image pixels of the data, ``(w, h)``, left intrinsics: with pixels or K the fuzzy levels use the
        central region only.
    options, reconstruction_flags
        :class:`~.options.RegistrationOptions`; the reconstruction's quality flags (any fails the result).
    context_points, context_normals
        Other pre-op structures (LPS mm), moved rigidly with the prostate in the last refinement and the prediction.
    target_mri, contact_points, memo, contour
        The point whose error is predicted (default: the model centroid); ``(K, 3)`` camera mm, the tissue under
        the instrument tips (None: no instruments); the pre-op's :class:`~._prepare.ModelMemo`; a
        :class:`~._contour.ContourTerm` joining the polish, the restarts and the covariance (or None).

    Returns
    -------
    RegistrationResult
        ``"failed"`` — never an exception — when implausible.
    """
    lap, opts = _Laps(), options or RegistrationOptions()
    memo = ModelMemo() if memo is None else memo
    view, ctx = (data_pixels, image_size, K), (context_points, context_normals)
    prob = prepare(model_points, model_normals, data_points, T_init, view, ctx, opts, memo)
    if isinstance(prob, RegistrationResult):
        prob.seconds = time.perf_counter() - lap.t0
        return prob
    lap("prepare")
    base = start_poses(prob, T_init)
    lap("prior")
    fit = coarse_to_fine(prob, base, opts, similarity)
    lap("fuzzy_levels")
    # count-weighted voxel means keep every stereo point's information (a subsample leaves the roll loose)
    wide, wide_w = voxel_downsample(prob.d_wide, opts.polish.voxel_mm, return_counts=True)
    prostate, structures = fit_structures(prob.m, prob.n, prob.cp, prob.cn, opts, memo)
    T_best, rejected = polish_stage(fit, prob, wide, wide_w, prostate, structures, opts, contour)
    lap("polish")
    T_best, prediction = confidence_stage(
        T_best, prob, wide, structures, target_mri, contact_points, opts, contour, rejected
    )
    lap("confidence")
    nonrigid = _nonrigid_stage(T_best, prob, wide, wide_w, prostate.points, prostate.normals, opts, similarity)
    if nonrigid is not None:
        fit.diagnostics["nonrigid"] = nonrigid.summary(prob.m)
        lap("nonrigid")
    result = report(T_best, prob, fit, nonrigid, opts)
    gate(result, prediction, reconstruction_flags, opts, similarity)
    lap("report")
    result.extras.update(timings_s=_rounded(lap.seconds), cpu_s=_rounded(lap.cpu))
    result.seconds = time.perf_counter() - lap.t0
    return result


def _rounded(seconds: dict[str, float]) -> dict[str, float]:
    return {k: round(v, 4) for k, v in seconds.items()}


@dataclass
class _Laps:
    """Seconds per stage, wall and CPU (the CPU seconds do not drift with a loaded machine's other jobs)."""

    t0: float = field(default_factory=time.perf_counter)
    c0: float = field(default_factory=time.process_time)
    seconds: dict[str, float] = field(default_factory=dict)
    cpu: dict[str, float] = field(default_factory=dict)

    def __call__(self, name: str) -> None:
        self.seconds[name] = time.perf_counter() - self.t0 - sum(self.seconds.values())
        self.cpu[name] = time.process_time() - self.c0 - sum(self.cpu.values())


def _nonrigid_stage(T_best, prob: Problem, wide, wide_w, m_fit, n_fit, opts: RegistrationOptions, similarity: bool):
    """The optional non-rigid refinement after the rigid pose (rigid mode only), or None."""
    no = opts.nonrigid
    if not no.enabled or similarity:
        return None
    nonrigid = refine_nonrigid(
        T_best, m_fit, n_fit, wide, wide_w, options=no, inlier_threshold_mm=opts.inlier_threshold_mm, seed=opts.seed
    )
    nonrigid.surface_camera = apply_transform(T_best, nonrigid.deform(prob.m, prob.n))
    nonrigid.normals_camera = prob.n @ T_best[:3, :3].T
    return nonrigid


__all__ = ["CONTEXT_ORGANS", "fit_structures", "register_surface", "surface_residuals"]
