"""Levenberg–Marquardt on the IRLS-weighted residuals of the fuzzy objective."""

from __future__ import annotations

import numpy as np

from ._step import apply_step


def levenberg_marquardt(terms, linearise, T: np.ndarray, max_iterations: int, step_tolerance: float = 1e-3):
    """LM on the IRLS-weighted residuals; a step is kept only if the robust cost drops.

    Fixed soft correspondences make the step short where the cost only drops once they are recomputed (sliding on
    a curved patch), so an accepted step is extrapolated (×2, ×4, …) while the cost keeps falling.  ``terms(T)``
    gives an evaluation with ``.cost`` and ``.pivot``, ``linearise(evaluation)`` its ``(residuals, Jacobian)``
    (:class:`~._objective.Level`).  Returns ``(T, cost, converged, iterations, last_step)``; converged when the
    last step is under *step_tolerance* (° and mm).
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
                # too small to matter: even extrapolated ×8 it would end the fit within the tolerance
                break
            T_new = apply_step(T, pivot, step)
            trial = terms(T_new)
            c_new = trial.cost
            if c_new <= cost:
                alpha = 1.0
                while alpha < 8:
                    T_try = apply_step(T, pivot, 2.0 * alpha * step)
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
            # no descent direction left: a (local) optimum
            converged = True
            last_step = 0.0
            break
        if last_step < step_tolerance or rel < 1e-7:
            converged = True
            break
    return T, cost, converged, it, last_step
