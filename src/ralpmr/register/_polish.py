"""The robust point-to-plane polish (level 3) and the gate that keeps or rejects it."""

from __future__ import annotations

import numpy as np

from ..transforms import apply_transform, make_transform, rotation_angle_deg, transform_scale
from ._cloud import FitSurface, ModelIndex
from ._step import apply_step, batch_pairs, point_to_plane_step, robust_sd, tukey_weights
from .options import PolishOptions

#: Largest rotation (°) of one polish step.
MAX_STEP_DEG = 2.0


def _fit_kernel(T, tree, m, nrm, d, dw, k: float, iterations: int, tol: float, contour=None):
    """Tukey point-to-plane steps at kernel *k* until under *tol* (° and mm): pose, iterations, last residuals.

    With a :class:`~._contour.ContourTerm`, its rows join each step's (an edge weighing ``contour.weight``
    mean data weights); the residuals returned are the surface's.
    """
    r, pairs = None, None
    used = 0
    for _ in range(iterations):
        used += 1
        # a tight bound on the full distance (1.5 k): pairs with the rim of a partial model pull sideways
        ok, yj, nj, r_k = next(batch_pairs(T[None], tree, m, nrm, d, k))
        if len(ok) < 50:
            break
        r = r_k
        w = tukey_weights(r, k) * dw[ok]
        if np.count_nonzero(w) < 20:
            break
        rows = None
        if contour is not None:
            _, rows, pairs = contour.step_rows(T[None], m, nrm, [pairs], used - 1)[0]
        if rows is not None:
            y_c, g_c, r_c, w_c = rows
            w_c = w_c * (contour.weight * float(np.mean(dw[ok])))
            yj, nj, r, w = (np.concatenate(a) for a in ((yj, y_c), (nj, g_c), (r, r_c), (w, w_c)))
        c, x, _ = point_to_plane_step(yj, nj, r, w, MAX_STEP_DEG)
        shift = np.linalg.norm(x[3:])
        if shift > 0.5 * k:
            x[3:] *= 0.5 * k / shift
        T = apply_step(T, c, x)
        if np.linalg.norm(x[:3]) < np.radians(tol) and np.linalg.norm(x[3:]) < tol:
            break
    return T, used, r


def refine_point_to_plane(
    T: np.ndarray,
    model_points: np.ndarray,
    model_normals: np.ndarray,
    data_points: np.ndarray,
    thresholds_mm=(4.0, 2.0),
    iterations: int = 15,
    data_weights: np.ndarray | None = None,
    adaptive_min_mm: float | None = None,
    info: dict | None = None,
    index: ModelIndex | None = None,
    contour=None,
) -> np.ndarray:
    """Robust point-to-plane Gauss–Newton refinement of a rigid ``T_mri_to_camera``.

    Each data point pairs with its nearest camera-facing model point; its signed residual along the model normal is
    weighted by *data_weights* and Tukey's biweight, the kernel annealed through *thresholds_mm*.  Steps turn about
    the weighted centre, capped at ``MAX_STEP_DEG`` and half the kernel.  With *adaptive_min_mm*, a last kernel at
    three robust SDs of the residuals (not below it) when tighter.  *info* receives the kernels and iterations;
    *index* is a prebuilt :class:`~._cloud.ModelIndex`; *contour* a :class:`~._contour.ContourTerm` whose rows join
    the steps.  The input pose comes back when too few points pair.
    """
    T = np.asarray(T, dtype=float).copy()
    m, nrm, d = (np.asarray(a, dtype=float) for a in (model_points, model_normals, data_points))
    dw = np.ones(len(d)) if data_weights is None else np.asarray(data_weights, dtype=float)
    reach = 1.5 * max(thresholds_mm)
    tree = ModelIndex(m, reach=reach) if index is None else index
    # data no kernel can reach are dropped once, not looked up every iteration
    dist, _ = tree.query((d - T[:3, 3]) @ T[:3, :3], k=1, distance_upper_bound=reach + 2.0 * max(thresholds_mm))
    near = np.isfinite(dist)
    d, dw = d[near], dw[near]
    schedule = [float(k) for k in thresholds_mm]
    last = len(schedule) - 1
    used: list[int] = []
    r = np.zeros(0)
    for stage, k in enumerate(schedule):
        # the wider kernels only bring the pose into the last one's reach
        T, n_iter, r_k = _fit_kernel(T, tree, m, nrm, d, dw, k, iterations, 0.02 if stage >= last else 0.1, contour)
        used.append(n_iter)
        r = r if r_k is None else r_k
        if adaptive_min_mm is not None and stage == last and len(r):
            k_fit = max(float(adaptive_min_mm), 3.0 * robust_sd(r[np.abs(r) < k]))
            if k_fit < 0.9 * k:
                schedule.append(k_fit)  # run next by this loop
    if info is not None:
        info.update(thresholds_mm=schedule, iterations=used)
    return T


def gated_polish(
    T_from: np.ndarray,
    surface: FitSurface,
    data: np.ndarray,
    data_weights: np.ndarray,
    po: PolishOptions,
    fuzzy_cost,
    reference_cost: float,
    centre_mri: np.ndarray,
    contour=None,
) -> tuple[np.ndarray, dict, np.ndarray | None]:
    """:func:`refine_point_to_plane` from *T_from* (at its scale) to a *surface*.

    *po* gives the kernels and the largest change kept (°, and mm at *centre_mri*): the polish may slide along the
    roll the fuzzy objective leaves flat, but a larger move, or one raising ``fuzzy_cost`` more than
    ``po.max_cost_increase`` above *reference_cost*, is rejected.  *contour*: as for :func:`refine_point_to_plane`.
    Returns the pose, the polish's figures, and the polish's end when it was rejected (else None): another
    minimum, which the confidence weighs as one.
    """
    scale = transform_scale(T_from)
    S = make_transform(np.eye(3) * scale, np.zeros(3))
    rigid_from = T_from @ np.linalg.inv(S)
    info: dict = {}
    scaled, tree = surface.at(scale)
    rigid_ref = refine_point_to_plane(
        rigid_from,
        scaled,
        surface.normals,
        data,
        po.thresholds_mm,
        po.iterations,
        data_weights=data_weights,
        adaptive_min_mm=po.adaptive_min_mm,
        info=info,
        index=tree,
        contour=contour,
    )
    T_ref = rigid_ref @ S
    change_deg = rotation_angle_deg(rigid_ref[:3, :3], rigid_from[:3, :3])
    change_mm = float(np.linalg.norm(apply_transform(T_ref, centre_mri) - apply_transform(T_from, centre_mri)))
    cost_ratio = float(fuzzy_cost(T_ref) / max(reference_cost, 1e-12))
    within = change_deg <= po.max_change_deg and change_mm <= po.max_change_mm
    accepted = within and cost_ratio <= 1.0 + po.max_cost_increase
    figures = {
        "n_data": int(len(data)),
        **info,
        "change_deg": float(change_deg),
        "change_mm": change_mm,
        "fuzzy_cost_ratio": cost_ratio,
        "accepted": bool(accepted),
    }
    return (T_ref, figures, None) if accepted else (T_from, figures, T_ref)
