"""Point-to-plane pairing and the damped, robustly weighted Gauss–Newton step (polish, probes, confidence)."""

from __future__ import annotations

import math

import numpy as np

from ..transforms import make_transform


def tukey_weights(r: np.ndarray, kernel_mm: float) -> np.ndarray:
    """Tukey's biweight ``(1 − u²)²`` of residuals *r*, ``u = |r| / kernel_mm``; 0 beyond the kernel."""
    u = np.abs(r) / kernel_mm
    return np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)


def tukey_loss(r: np.ndarray, kernel_mm: float) -> np.ndarray:
    """Tukey's loss ``1 − (1 − u²)³`` (0–1, 1 beyond the kernel) of residuals *r*, ``u = r / kernel``."""
    u2 = np.minimum((r / kernel_mm) ** 2, 1.0)
    return 1.0 - (1.0 - u2) ** 3


def robust_sd(r: np.ndarray) -> float:
    """Standard deviation of Gaussian residuals from their median absolute value (1.4826 · MAD about 0)."""
    return 1.4826 * float(np.median(np.abs(r)))


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``[v]×`` of (…, 3) vectors → (…, 3, 3)."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def plane_jacobian(y: np.ndarray, c: np.ndarray, n: np.ndarray) -> np.ndarray:
    """``[(y − c) × n, n]``: point-to-plane Jacobian (rotation about *c*, translation), ``np.cross``'s bits faster."""
    v = y - c
    J = np.empty(v.shape[:-1] + (6,))
    J[..., 0] = v[..., 1] * n[..., 2] - v[..., 2] * n[..., 1]
    J[..., 1] = v[..., 2] * n[..., 0] - v[..., 0] * n[..., 2]
    J[..., 2] = v[..., 0] * n[..., 1] - v[..., 1] * n[..., 0]
    J[..., 3:] = n
    return J


def batch_pairs(Ts, tree, model_points, model_normals, data_points, kernel_mm):
    """Per pose of *Ts* (K, 4, 4), from one tree query: the data rows with a facing model point within
    ``1.5 · kernel_mm``, the camera-frame model points and normals, and the signed residuals."""
    N = len(data_points)
    q = np.concatenate([(data_points - T[:3, 3]) @ T[:3, :3] for T in Ts])
    dist, j = tree.query(q, k=1, distance_upper_bound=1.5 * kernel_mm)
    for i, T in enumerate(Ts):
        R, t = T[:3, :3], T[:3, 3]
        rows = np.flatnonzero(np.isfinite(dist[i * N : (i + 1) * N]))
        ji = j[i * N + rows]
        y = model_points[ji] @ R.T + t
        n = model_normals[ji] @ R.T
        facing = np.einsum("ij,ij->i", n, -y) > 0.0
        rows, y, n = rows[facing], y[facing], n[facing]
        yield rows, y, n, np.einsum("ij,ij->i", data_points[rows] - y, n)


def point_to_plane_step(y, n, r, w, max_step_deg: float) -> tuple[np.ndarray, np.ndarray, float]:
    """One weighted, damped step for paired model points *y*, normals *n* (camera mm), residuals *r*, weights *w*.

    Returns the rotation centre (the weighted centroid), the step (rotation vector in rad, translation in mm;
    rotations clamped to *max_step_deg*) and the rotation's size before clamping (rad).
    """
    c = (w @ y) / w.sum()  # np.average's argument checks cost more than the sum, per step
    J = plane_jacobian(y, c, n)
    JW = J * w[:, None]
    H = JW.T @ J
    # Levenberg damping: directions the surface leaves loose must not take large steps on noise
    H += 1e-2 * np.diag(np.diag(H)) + 1e-9 * np.trace(H) * np.eye(6)
    x = np.linalg.solve(H, JW.T @ r)
    angle = float(np.linalg.norm(x[:3]))
    if angle > np.radians(max_step_deg):
        x[:3] *= np.radians(max_step_deg) / angle
    return c, x, angle


def rotvec_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation matrix of rotation vector *v* (rad) by Rodrigues' formula: scipy's to ~1e-16, at a tenth of the cost."""
    x, y, z = (float(a) for a in v)
    theta = math.sqrt(x * x + y * y + z * z)
    if theta < 1e-12:
        return np.eye(3)
    x, y, z = x / theta, y / theta, z / theta
    s, c = math.sin(theta), math.cos(theta)
    C = 1.0 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


def apply_step(T: np.ndarray, c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``T`` moved by step *x* (rotation vector about *c*, translation[, log-scale about *c*]), left-multiplied."""
    Rs = rotvec_matrix(x[:3])
    s = float(np.exp(x[6])) if len(x) > 6 else 1.0
    return make_transform(s * Rs, c - s * Rs @ c + x[3:6]) @ T
