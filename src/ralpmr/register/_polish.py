"""The robust point-to-plane polish (level 3) and the gate that keeps or rejects it."""

from __future__ import annotations

import numpy as np

from ..transforms import apply_transform, make_transform, rotation_angle_deg
from ._cloud import ModelIndex, ScaledIndex, scale_of
from ._step import apply_step, point_to_plane_step, robust_sd, tukey_weights


def _fit_kernel(
    T, tree, m, nrm, d, dw, k: float, iterations: int, facing_min_cos: float, max_step_deg: float, tol: float,
    contour=None,
):  # fmt: skip
    """Tukey point-to-plane steps at kernel *k* until the step is under *tol* (° and mm).

    With a :class:`~._contour.ContourTerm`, its rows join each step's.  Returns the pose, the
    iterations and the last (surface) residuals (None with too few pairs).
    """
    r = None
    used = 0
    for _ in range(iterations):
        used += 1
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
        w = tukey_weights(r, k) * dw[ok]
        if np.count_nonzero(w) < 20:
            break
        rows = None if contour is None else contour.rows(T, m, nrm)
        if rows is None:
            c, x, _ = point_to_plane_step(yj, nj, r, w, max_step_deg)
        else:
            y_c, g_c, r_c, w_c = rows
            w_c = w_c * (contour.weight * float(np.mean(dw[ok])))
            y2, n2, r2, w2 = (np.concatenate(a) for a in ((yj, y_c), (nj, g_c), (r, r_c), (w, w_c)))
            c, x, _ = point_to_plane_step(y2, n2, r2, w2, max_step_deg)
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
    facing_min_cos: float = 0.0,
    data_weights: np.ndarray | None = None,
    max_step_deg: float = 2.0,
    adaptive_min_mm: float | None = None,
    info: dict | None = None,
    index: ModelIndex | None = None,
    contour=None,
) -> np.ndarray:
    """Robust point-to-plane Gauss–Newton refinement of a rigid ``T_mri_to_camera``.

    Each data point is paired with its nearest camera-facing model point (looked up in the model
    frame); the signed residuals along the model normal are weighted by *data_weights* and by
    Tukey's biweight of width annealed through *thresholds_mm* (farther points get no weight).
    Steps turn about the weighted centre, capped at *max_step_deg* and half the kernel.  With
    *adaptive_min_mm*, a last kernel at three robust SDs of the residuals (not below it) when that
    is tighter.  *info* receives the kernels and the iterations per kernel; *index* is a prebuilt
    :class:`~._cloud.ModelIndex` of the model; *contour* a :class:`~._contour.ContourTerm` whose rows
    join the steps.  Returns the refined pose (the input when too few
    points fall within the kernel).
    """
    T = np.asarray(T, dtype=float).copy()
    m = np.asarray(model_points, dtype=float)
    nrm = np.asarray(model_normals, dtype=float)
    d = np.asarray(data_points, dtype=float)
    dw = np.ones(len(d)) if data_weights is None else np.asarray(data_weights, dtype=float)
    reach = 1.5 * max(thresholds_mm)
    tree = ModelIndex(m, reach=reach) if index is None else index
    # data no kernel can reach are dropped once, not looked up every iteration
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
        # the wider kernels only bring the pose into the last one's reach
        tol = 0.02 if stage >= len(schedule) else 0.1
        T, n_iter, r_k = _fit_kernel(T, tree, m, nrm, d, dw, k, iterations, facing_min_cos, max_step_deg, tol, contour)
        used.append(n_iter)
        r = r if r_k is None else r_k
        if adaptive_min_mm is not None and stage == len(thresholds_mm) and len(r):
            sd = robust_sd(r[np.abs(r) < k])
            k_fit = max(float(adaptive_min_mm), 3.0 * sd)
            if k_fit < 0.9 * k:
                schedule.append(k_fit)
    if info is not None:
        info.update(thresholds_mm=schedule, iterations=used)
    return T


def gated_polish(
    T_from: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    data: np.ndarray,
    data_weights: np.ndarray,
    thresholds_mm,
    *,
    iterations: int,
    adaptive_min_mm: float | None,
    max_change_deg: float,
    max_change_mm: float,
    max_cost_increase: float,
    fuzzy_cost,
    reference_cost: float,
    centre_mri: np.ndarray,
    index: ScaledIndex | None = None,
    contour=None,
) -> tuple[np.ndarray, dict]:
    """:func:`refine_point_to_plane` from *T_from*, kept only when the fuzzy objective allows it.

    A similarity pose keeps its scale.  The polish may move freely along the roll/slide the fuzzy
    objective leaves flat; a move raising ``fuzzy_cost`` more than *max_cost_increase* above
    *reference_cost* (the data hold surfaces the kernel cannot tell apart), or beyond
    *max_change_deg* / *max_change_mm* at *centre_mri*, is rejected.  *contour*: as for
    :func:`refine_point_to_plane`.  Returns the pose and the
    polish's figures.
    """
    scale = scale_of(T_from)
    S = make_transform(np.eye(3) * scale, np.zeros(3))
    rigid_from = T_from @ np.linalg.inv(S)
    info: dict = {}
    scaled, tree = (points * scale, None) if index is None else index.at(scale)
    rigid_ref = refine_point_to_plane(
        rigid_from,
        scaled,
        normals,
        data,
        thresholds_mm,
        iterations,
        data_weights=data_weights,
        adaptive_min_mm=adaptive_min_mm,
        info=info,
        index=tree,
        contour=contour,
    )
    T_ref = rigid_ref @ S
    change_deg = rotation_angle_deg(rigid_ref[:3, :3], rigid_from[:3, :3])
    change_mm = float(np.linalg.norm(apply_transform(T_ref, centre_mri) - apply_transform(T_from, centre_mri)))
    cost_ratio = float(fuzzy_cost(T_ref) / max(reference_cost, 1e-12))
    accepted = change_deg <= max_change_deg and change_mm <= max_change_mm and cost_ratio <= 1.0 + max_cost_increase
    return (T_ref if accepted else T_from), {
        "n_data": int(len(data)),
        **info,
        "change_deg": float(change_deg),
        "change_mm": change_mm,
        "fuzzy_cost_ratio": cost_ratio,
        "accepted": bool(accepted),
    }
