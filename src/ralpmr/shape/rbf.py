"""Radial-basis residual on the sphere: ``G(u) = Σ_j w_j λ(d_j(u))`` (equation 3).

``d_j(u) = 1 - u · c_j`` is the cosine distance from direction ``u`` to centre
``c_j``; ``λ(d) = exp(-(d/h)²)`` for ``d < 3h`` and 0 beyond (a Gaussian with
compact support, so each centre only touches a cap of the sphere).  Centres
come in levels — the vertices of geodesic domes of rising frequency — and each
level's width ``h`` follows its centre spacing.  The weights are solved level by
level on what the previous levels left (coarse shape first, detail last),
each a linear least-squares problem with a small ridge so that centres with
little data stay near zero instead of oscillating.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .icosphere import geodesic_dome, mean_edge_angle

SUPPORT = 3.0  # in units of h: exp(-9) ≈ 1e-4, so the cut is invisible


def level_width(frequency: int, width_factor: float = 1.0) -> float:
    """Cosine-distance width ``h`` for centres of a dome of *frequency*: ``κ (1 - cos θ)``, θ the centre spacing."""
    theta = mean_edge_angle(frequency)
    return float(width_factor * (1.0 - np.cos(theta)))


def rbf_matrix(u: np.ndarray, centres: np.ndarray, h: float) -> np.ndarray:
    """``(N, M)`` values ``λ(1 - u_i · c_j)`` of the compactly supported Gaussian."""
    d = 1.0 - np.asarray(u, float) @ np.asarray(centres, float).T
    inside = d < SUPPORT * h
    phi = np.zeros_like(d)
    phi[inside] = np.exp(-((d[inside] / h) ** 2))  # fine levels touch few points: skip the rest
    return phi


@dataclass
class RBFLevel:
    frequency: int
    centres: np.ndarray
    h: float
    weights: np.ndarray

    def __call__(self, u: np.ndarray) -> np.ndarray:
        return rbf_matrix(u, self.centres, self.h) @ self.weights


@dataclass
class RBFResidual:
    """The fitted hierarchy; ``G(u)`` is the sum over its levels."""

    levels: list[RBFLevel] = field(default_factory=list)

    @property
    def n_params(self) -> int:
        return int(sum(len(level.weights) for level in self.levels))

    def __call__(self, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, float)
        g = np.zeros(len(u))
        for level in self.levels:
            g += level(u)
        return g

    def to_dict(self) -> dict:
        return {
            "levels": [{"frequency": lv.frequency, "h": lv.h, "weights": lv.weights.tolist()} for lv in self.levels]
        }

    @classmethod
    def from_dict(cls, d: dict) -> RBFResidual:
        levels = []
        for lv in d.get("levels", []):
            centres, _ = geodesic_dome(int(lv["frequency"]))
            levels.append(RBFLevel(int(lv["frequency"]), centres, float(lv["h"]), np.asarray(lv["weights"], float)))
        return cls(levels)


def fit_rbf(
    u: np.ndarray,
    target: np.ndarray,
    frequencies=(1, 2, 4),
    *,
    ridge: float = 1e-3,
    width_factor: float = 1.0,
    sample_weight: np.ndarray | None = None,
) -> RBFResidual:
    """Fit ``G`` to *target* at unit directions *u*, one level at a time.

    Parameters
    ----------
    u
        ``(N, 3)`` unit directions of the data.
    target
        ``(N,)`` values ``G`` should take there (for the hybrid model:
        ``1 - ρ / r_ESQ(u)``).
    frequencies
        Dome frequency of each level (1, 2, 4 → 12, 42, 162 centres).
    ridge
        Tikhonov weight relative to the mean diagonal of each level's normal matrix.
    width_factor
        Scales every level's Gaussian width.
    sample_weight
        Optional per-point weights (e.g. to even out dense and sparse slices).
    """
    u = np.asarray(u, float)
    residual = np.asarray(target, float).copy()
    sw = np.ones(len(u)) if sample_weight is None else np.asarray(sample_weight, float)
    levels = []
    for freq in frequencies:
        centres, _ = geodesic_dome(int(freq))
        h = level_width(int(freq), width_factor)
        phi = rbf_matrix(u, centres, h)
        a = phi.T @ (phi * sw[:, None])
        lam = ridge * max(float(np.mean(np.diag(a))), 1e-12)
        w = np.linalg.solve(a + lam * np.eye(len(centres)), phi.T @ (sw * residual))
        residual -= phi @ w
        levels.append(RBFLevel(int(freq), centres, h, w))
    return RBFResidual(levels)
