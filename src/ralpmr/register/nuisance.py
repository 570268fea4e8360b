"""The deformation under the instruments estimated with the pose: nuisance parameters of the final fit.

Per group of contacts, a Gaussian displacement field (its 3D displacement at the centre, fixed width) joins the 6
rigid parameters, solved by damped Gauss–Newton on the confidence's Tukey point-to-plane residuals.
"""

from __future__ import annotations

import numpy as np

from ._step import apply_step, plane_jacobian, robust_sd, tukey_weights


def contact_centres(contacts: np.ndarray, merge_mm: float) -> np.ndarray:
    """One centre per group of contacts closer than *merge_mm* (greedy, in order): the group means."""
    c = np.asarray(contacts, float).reshape(-1, 3)
    groups: list[list[int]] = []
    for i, p in enumerate(c):
        for g in groups:
            if np.linalg.norm(c[g].mean(axis=0) - p) < merge_mm:
                g.append(i)
                break
        else:
            groups.append([i])
    return np.array([c[g].mean(axis=0) for g in groups]).reshape(-1, 3)


def _weighted_system(yn_r, centres, amp, width_mm, kernel_mm):
    """Joint Jacobian (rigid 6 + 3 per centre), residuals with the fields, Tukey weights, centre (None: few pairs)."""
    y, n, r = yn_r
    g = np.exp(-np.sum((y[:, None, :] - centres[None, :, :]) ** 2, axis=2) / (2.0 * width_mm**2))  # (N, K)
    r_c = r - np.einsum("ik,ij,kj->i", g, n, amp)
    w = tukey_weights(r_c, kernel_mm)
    if np.count_nonzero(w) < 20:
        return None
    c = (w @ y) / w.sum()
    J = np.hstack([plane_jacobian(y, c, n), (g[:, :, None] * n[:, None, :]).reshape(len(y), -1)])
    return J, r_c, w, c


def fit_pose_with_retractions(
    T,
    pairs,
    contacts,
    *,
    kernel_mm: float = 2.0,
    width_mm: float = 7.0,
    prior_mm: float = 3.0,
    iterations: int = 15,
    max_step_deg: float = 2.0,
) -> dict | None:
    """Rigid pose and a Gaussian displacement field per contact group, solved jointly from *T*.

    ``pairs(T)`` gives the camera-frame model points, normals and signed residuals at *T*; *contacts* ``(K, 3)``
    camera mm are the tissue under the jaws; *width_mm* and *prior_mm* a field's width and the prior SD of its
    displacement.  Returns ``T``, ``amplitudes_mm`` (G, 3), ``centres``, ``H`` (the data's joint information, rigid
    first), ``residuals`` (weighted-in, fields applied), ``centre`` and ``converged``, or None with too few pairs.
    """
    centres = contact_centres(contacts, merge_mm=width_mm)
    if not len(centres):
        return None
    T = np.asarray(T, float).copy()
    amp = np.zeros((len(centres), 3))
    converged = False
    for it in range(iterations + 1):
        system = _weighted_system(pairs(T), centres, amp, width_mm, kernel_mm)
        if system is None:
            return None
        J, r_c, w, c = system
        JW = J * w[:, None]
        H = JW.T @ J
        if converged or it == iterations:
            break
        s2 = max(robust_sd(r_c[w > 0]) ** 2, 1e-4)
        prior = np.zeros(len(H))
        prior[6:] = s2 / prior_mm**2
        # the prior pulls the displacement (not the step) to zero
        rhs = JW.T @ r_c - prior * np.concatenate([np.zeros(6), amp.ravel()])
        x = np.linalg.solve(H + np.diag(prior) + 1e-2 * np.diag(np.diag(H)) + 1e-9 * np.trace(H) * np.eye(len(H)), rhs)
        ang = float(np.linalg.norm(x[:3]))
        if ang > np.radians(max_step_deg):
            x[:3] *= np.radians(max_step_deg) / ang
        T = apply_step(T, c, x[:6])
        amp += x[6:].reshape(-1, 3)
        converged = bool(ang < np.radians(0.02) and np.linalg.norm(x[3:6]) < 0.02 and np.abs(x[6:]).max() < 0.02)
    return dict(T=T, amplitudes_mm=amp, centres=centres, H=H, residuals=r_c[w > 0], centre=c, converged=converged)


def marginal_rigid_information(H: np.ndarray) -> np.ndarray:
    """Schur complement of the nuisance block: the 6×6 rigid information with the nuisance estimated."""
    Hrr, Hrn, Hnn = H[:6, :6], H[:6, 6:], H[6:, 6:]
    if not Hnn.size:
        return Hrr
    return Hrr - Hrn @ np.linalg.solve(Hnn, Hrn.T)
