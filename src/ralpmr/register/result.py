"""The outcome of one surface registration, as the CLI and the capture pipeline report it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING

import numpy as np

from ..transforms import transform_to_list

if TYPE_CHECKING:
    from .nonrigid import NonRigidResult

#: Residual (mm) under which a stereo point counts as lying on the registered surface.
INLIER_THRESHOLD_MM = 3.0


def residual_summary(residuals_mm, inlier_threshold_mm: float = INLIER_THRESHOLD_MM) -> dict:
    """``mean/median/p95_residual_mm`` of the inliers (NaN without) and the ``inlier_fraction`` of all points.

    The one definition every registration, re-scoring and manual correction reports.
    """
    r = np.abs(np.asarray(residuals_mm, dtype=float).reshape(-1))
    r = r[np.isfinite(r)]
    inl = r[r < inlier_threshold_mm]
    nan = float("nan")
    return {
        "mean_residual_mm": float(inl.mean()) if len(inl) else nan,
        "median_residual_mm": float(np.median(inl)) if len(inl) else nan,
        "p95_residual_mm": float(np.percentile(inl, 95)) if len(inl) else nan,
        "inlier_fraction": float(len(inl) / len(r)) if len(r) else 0.0,
    }


def failed_result(reason: str, T, **fields) -> RegistrationResult:
    """A failed result (confidence 0) that keeps the pose *T* for diagnostics."""
    return RegistrationResult("failed", reason, np.asarray(T, dtype=float), confidence=0.0, **fields)


@dataclass
class RegistrationResult:
    """Result of :func:`ralpmr.register.register_surface` (``T_mri_to_camera``: LPS mm → left camera mm).

    *status* is ``"ok"`` or ``"failed"`` (the best pose kept for diagnostics, not to be overlaid), *reason* why in
    one line.  The residual figures are :func:`residual_summary`'s; *coverage* is the share of the visible model
    points in the data's footprint with data within the threshold; *extras* the diagnostics; *confidence* the
    probability of a target error under 2 mm beside the predicted (≈ 90 %) errors, or None; *nonrigid* the optional
    :class:`~.nonrigid.NonRigidResult` (``T_mri_to_camera`` stays rigid).
    """

    status: str
    reason: str
    T_mri_to_camera: np.ndarray
    mean_residual_mm: float = float("nan")
    median_residual_mm: float = float("nan")
    p95_residual_mm: float = float("nan")
    inlier_fraction: float = 0.0
    coverage: float = 0.0
    seconds: float = 0.0
    n_data_used: int = 0
    n_dropped_nan: int = 0
    residuals_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    scale: float = 1.0
    n_starts: int = 0
    converged: bool = False
    extras: dict = field(default_factory=dict)
    nonrigid: NonRigidResult | None = None
    confidence: float | None = None
    predicted_tre_mm: float | None = None
    predicted_rotation_deg: float | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def fail(self, why: str) -> None:
        """Mark the result failed, *why* first among its reasons."""
        self.status, self.reason = "failed", why + ("; " + self.reason if self.reason else "")

    def to_dict(self, include_residuals: bool = False) -> dict:
        """JSON-ready dictionary: the scalar fields in their order (non-finite numbers as None), the diagnostics."""
        out: dict = {"status": self.status, "reason": self.reason}
        out["T_mri_to_camera"] = transform_to_list(self.T_mri_to_camera)
        for f in fields(self):
            if f.name not in out and f.type in _JSON_TYPES:
                out[f.name] = _JSON_TYPES[f.type](getattr(self, f.name))
        out["method"] = "fuzzy-correspondence proximity + coverage, LM coarse-to-fine"
        if self.extras:
            out["diagnostics"] = self.extras
            if "nonrigid" in self.extras:
                out["nonrigid"] = self.extras["nonrigid"]
        if include_residuals:
            out["residuals_mm"] = [float(r) for r in self.residuals_mm]
        return out


def finite_or_none(v) -> float | None:
    """*v* as a float, or None when it is None or not finite (what JSON can hold)."""
    return None if v is None or not np.isfinite(v) else float(v)


#: How :meth:`RegistrationResult.to_dict` writes a field of each (annotated) type.
_JSON_TYPES: dict[str, Callable] = {"float": finite_or_none, "float | None": finite_or_none, "int": int, "bool": bool}
