"""The ambiguity restarts of the confidence: the final pose turned about its loosest axes and refitted, batched."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..transforms import apply_transform, rotation_angle_deg
from ._step import apply_step, batch_pairs, point_to_plane_step, tukey_loss, tukey_weights

if TYPE_CHECKING:
    from .confidence import ConfidenceParams


def point_losses(Ts, tree, model_points, model_normals, data_points, kernel_mm: float, contour=None) -> np.ndarray:
    """Tukey loss (0–1) of every data point at each pose of *Ts* (K, 4, 4) → (K, N); 1 where unpaired.

    With a :class:`~._contour.ContourTerm`, its edges' losses follow: (K, N + E).
    """
    loss = np.ones((len(Ts), len(data_points)))
    for k, (rows, _, _, r) in enumerate(batch_pairs(Ts, tree, model_points, model_normals, data_points, kernel_mm)):
        loss[k, rows] = tukey_loss(r, kernel_mm)
    if contour is None:
        return loss
    return np.hstack([loss, np.array([ev[0] for ev in contour.paired_many(Ts, model_points, model_normals)])])


def cost_ratio(loss_a: np.ndarray, loss_b: np.ndarray, weights: np.ndarray | None = None) -> float:
    """Cost of pose b relative to pose a on the data either explains (loss < 1 at a or b), *weights* per datum."""
    used = (loss_a < 1.0) | (loss_b < 1.0)
    if not used.any():
        return 1.0
    w = np.ones(len(loss_a)) if weights is None else np.asarray(weights, float)
    return float((w[used] @ loss_b[used] + 1.0) / (w[used] @ loss_a[used] + 1.0))


def refit_point_to_plane(
    Ts,
    tree,
    model_points,
    model_normals,
    data_points,
    kernel_mm: float,
    iterations: int = 8,
    max_step_deg: float = 4.0,
    contour=None,
):
    """A few Tukey point-to-plane Gauss–Newton steps from each pose of *Ts* (K, 4, 4).

    A start stops once its step is under 0.05° / 0.05 mm (*settled*) or fewer than 20 pairs carry weight, at the
    last pose it was paired at.  With a :class:`~._contour.ContourTerm` its rows join the steps (an edge weighing
    ``contour.weight`` data points, its pairs searched every ``contour.refresh`` steps) and its edges' losses
    follow the points', their pairs searched at the end pose.  Returns ``(K, 4, 4)`` end poses,
    ``(K,)`` settled and ``(K, N)`` point losses (``(K, N + E)`` with a contour).
    """
    T = np.array(Ts, dtype=float).reshape(-1, 4, 4)
    n_edges = 0 if contour is None else len(contour.edges.silhouette_px)
    settled, T_scored = np.zeros(len(T), dtype=bool), T.copy()
    losses = np.ones((len(T), len(data_points) + n_edges))
    moving = list(range(len(T)))
    pairs: list = [None] * len(T)
    stale = np.zeros(len(T), dtype=bool)  # scored with pairs searched at an earlier pose
    for step in range(iterations):
        if not moving:
            break
        still = []
        outlines = [(None,) * 3] * len(moving)
        if contour is not None:
            outlines = contour.step_rows(T[moving], model_points, model_normals, [pairs[k] for k in moving], step)
        for k, (rows, y, n, r), (outline_loss, extra, found) in zip(
            moving, batch_pairs(T[moving], tree, model_points, model_normals, data_points, kernel_mm), outlines
        ):
            pairs[k] = found  # what the restart's next steps move
            w = tukey_weights(r, kernel_mm)
            T_scored[k], losses[k] = T[k], 1.0
            losses[k, rows] = tukey_loss(r, kernel_mm)
            if contour is not None:
                losses[k, len(data_points) :] = outline_loss
                stale[k] = step % contour.refresh != 0
            if np.count_nonzero(w) < 20:
                continue
            if extra is not None:
                y, n, r, w = (np.concatenate(a) for a in zip((y, n, r, w), extra[:3] + (extra[3] * contour.weight,)))
            c, x, ang = point_to_plane_step(y, n, r, w, max_step_deg)
            T[k] = apply_step(T[k], c, x)
            if ang < np.radians(0.05) and np.linalg.norm(x[3:]) < 0.05:
                settled[k] = True
            else:
                still.append(k)
        moving = still
    if stale.any():  # scored as :func:`point_losses` scores: pairs searched at the end pose
        for j, (outline_loss, *_) in zip(
            np.flatnonzero(stale), contour.paired_many(T_scored[stale], model_points, model_normals)
        ):
            losses[j, len(data_points) :] = outline_loss
    return T_scored, settled, losses


def _probe_starts(T, H, c, p: ConfidenceParams) -> np.ndarray:
    """The pose turned by ±``probe_deg`` about the two loosest rotation axes of *H*, with their translations."""
    coupling = -np.linalg.pinv(H[3:, 3:]) @ H[3:, :3]
    S = H[:3, :3] + H[:3, 3:] @ coupling
    _, evecs = np.linalg.eigh(0.5 * (S + S.T))
    starts = []
    for axis, sign, angle in ((a, sg, ang) for ang in p.probe_deg for a in evecs[:, :2].T for sg in (1.0, -1.0)):
        omega = sign * np.radians(angle) * axis
        starts.append(apply_step(T, c, np.concatenate([omega, coupling @ omega])))
    return np.array(starts)


def probe_minima(T, tree, m, nrm, d, H, c, target_mri, target_cam, p: ConfidenceParams, previous=None, contour=None,
                 alternatives=None):  # fmt: skip
    """Ambiguity at the target and in rotation, each probe and the best, from restarts about the loosest axes.

    *previous* (``ends, settled, losses`` of the restarts about a pose within ``hop_reuse_deg``) is re-scored.
    *contour*: the restarts fit and are scored with it (:func:`refit_point_to_plane`).  *alternatives*: poses
    known to be other minima, scored like settled restarts but never the best (a polish rejected for going
    too far found one: at 40 % outliers with the context, the fuzzy pose 27.6° off was kept and reported ok,
    predicted 1.1 mm, while its polish went to the truth at a 1 % different fuzzy cost).
    Returns ``(ambiguity tre, ambiguity rotation, probes, best, the alternatives' figures or None)``.
    """
    dp = _probe_data(d, p)
    if previous is None:
        starts = _probe_starts(T, H, c, p)
        ends, settled, losses = refit_point_to_plane(
            starts, tree, m, nrm, dp, p.kernel_mm, p.probe_iterations, contour=contour
        )
    else:
        ends, settled, losses = previous
    loss0, weights = _reference_loss(T, tree, m, nrm, dp, p, contour)
    candidates = [(T_end, bool(ok), loss, True) for T_end, ok, loss in zip(ends, settled, losses)]
    if alternatives is not None:
        alt_losses = point_losses(np.asarray(alternatives, float), tree, m, nrm, dp, p.kernel_mm, contour)
        candidates += [(T_alt, True, loss, False) for T_alt, loss in zip(alternatives, alt_losses)]
    amb_tre, amb_rot = 0.0, 0.0
    probes: list[dict] = []
    scored: list[dict] = []
    best_ratio, best_T = np.inf, None
    for T_end, ok, loss, restart in candidates:
        ratio, tre, rot = _scored(T, T_end, loss0, loss, weights, target_mri, target_cam)
        (probes if restart else scored).append(_figures(ratio, tre, rot, ok))
        # only a restart that settled is another minimum (one still sliding is on a slope)
        if ok and ratio <= p.ambiguity_cost_ratio:
            amb_tre, amb_rot = max(amb_tre, tre), max(amb_rot, rot)
        # the pose moves only to another minimum: a hop to a restart still sliding took 40 % outlier
        # problems from 1.2° to 8-10° off, reported ok (its cost was lower only on the way down a slope)
        if restart and ok and ratio < best_ratio:
            best_ratio, best_T = ratio, T_end
    best = {"cost_ratio": float(best_ratio), "T": best_T, "ends": ends, "settled": settled, "losses": losses}
    return amb_tre, amb_rot, probes, best, (scored if alternatives is not None else None)


def _probe_data(d, p: ConfidenceParams):
    # an even subsample bounds the restarts' cost on very dense data
    return d[:: max(1, len(d) // p.probe_max_points)]


def _reference_loss(T, tree, m, nrm, dp, p: ConfidenceParams, contour):
    """The per-point losses at *T* and the weights that make costs of them (the contour's rows weighed)."""
    loss0 = point_losses(T[None], tree, m, nrm, dp, p.kernel_mm, contour)[0]
    weights = None
    if contour is not None:
        weights = np.concatenate([np.ones(len(dp)), np.full(len(loss0) - len(dp), contour.weight)])
    return loss0, weights


def _scored(T, T_end, loss0, loss, weights, target_mri, target_cam) -> tuple[float, float, float]:
    """``(cost ratio, distance at the target, rotation)`` of the pose *T_end* against *T*."""
    ratio = cost_ratio(loss0, loss, weights)
    tre = float(np.linalg.norm(apply_transform(T_end, np.asarray(target_mri, float)) - target_cam))
    return ratio, tre, rotation_angle_deg(T_end[:3, :3], T[:3, :3])


def _figures(ratio: float, tre: float, rot: float, settled: bool) -> dict:
    return {"cost_ratio": round(ratio, 4), "tre_mm": round(tre, 3), "rotation_deg": round(rot, 3), "settled": settled}
