"""Levenberg–Marquardt on the IRLS-weighted residuals of the fuzzy objective."""

from __future__ import annotations

import numpy as np

from ..transforms import make_transform
from ._step import rotvec_matrix


def increment(params: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """The pose increment of *params* (rotation vector, translation, [log-scale]) about *pivot*."""
    Rd = rotvec_matrix(params[:3])
    s = float(np.exp(params[6])) if len(params) > 6 else 1.0
    return make_transform(s * Rd, pivot - s * Rd @ pivot + params[3:6])


def levenberg_marquardt(terms, linearise, T: np.ndarray, max_iterations: int, step_tolerance: float = 1e-3):
    """LM on the IRLS-weighted residuals; a step is kept only if the robust cost drops.

    Fixed soft correspondences make the Gauss–Newton step short in the directions
    where the cost only drops once the correspondences are recomputed (sliding on a
    curved patch), so an accepted step is extrapolated (×2, ×4, …) while the true
    cost keeps falling — a line search along the LM direction.

    Parameters
    ----------
    terms, linearise
        ``terms(T)`` → an evaluation with ``.cost`` and ``.pivot``; ``linearise(evaluation)`` →
        ``(residuals, Jacobian)`` about that pivot (a level's
        :meth:`ralpmr.register._objective.Level.terms` with its ``n_vis0`` bound, and its
        :meth:`~ralpmr.register._objective.Level.linearise`).  The accepted trial's evaluation
        is linearised as it is, not evaluated again.
    T
        Start pose (4x4).
    max_iterations, step_tolerance
        Iteration cap; convergence when the last accepted step is below this (degrees and mm).

    Returns
    -------
    (T, cost, converged, iterations, last_step)
    """
    current = terms(T)
    cost, pivot = current.cost, current.pivot
    r, J = linearise(current)
    mu = 1e-3
    converged = False
    last_step = np.inf
    it = 0
    rel = 1.0
    for _ in range(max_iterations):
        it += 1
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
            if max(np.degrees(np.linalg.norm(step[:3])), np.linalg.norm(step[3:6])) < step_tolerance / 8.0:
                # The damping has shrunk the step below what could matter: even accepted and
                # extrapolated ×8 it would end the fit as converged, moving the pose by less
                # than the tolerance.  (Trying the ever smaller steps down to mu = 1e8 was
                # ~10 of the demo's 58 objective evaluations, all rejected.)
                break
            T_new = increment(step, pivot) @ T
            trial = terms(T_new)
            c_new = trial.cost
            if c_new <= cost:
                alpha = 1.0
                while alpha < 8:
                    T_try = increment(2.0 * alpha * step, pivot) @ T
                    further = terms(T_try)
                    if further.cost >= c_new:
                        break
                    alpha, T_new, c_new, trial = 2.0 * alpha, T_try, further.cost, further
                rel = (cost - c_new) / max(cost, 1e-12)
                cost, pivot = trial.cost, trial.pivot
                r, J = linearise(trial)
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
