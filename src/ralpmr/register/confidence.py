"""How wrong can a surface registration be?  The predicted error at the target and the confidence.

:func:`predict_registration_error` combines, at the final pose (``docs/registration.md``, "Knowing when it is
wrong"), the pose covariance of its Tukey point-to-plane residuals, distinct minima of similar cost (restarts
about the loosest axes, :mod:`._probes`) and the deformation under the instruments (the linearised bias of a bump
at the contacts, :func:`deformation_bias`):
``predicted_tre_mm = max(covariance, ambiguity) ⊕ deformation ⊕ floor`` at the 90 % radius, likewise the rotation;
``confidence = P(χ²₃ < (K90 · tolerance / predicted)²)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..transforms import apply_transform
from ._cloud import ModelIndex
from ._probes import probe_minima
from ._step import batch_pairs, plane_jacobian, robust_sd, skew, tukey_weights

#: 90 % radius of a standard 3D Gaussian (sqrt of the χ²₃ 0.9 quantile).
K90_3D = 2.5003


@dataclass(frozen=True)
class ConfidenceParams:
    """Settings of the confidence stage (``RegistrationOptions.confidence``) and of :func:`predict_registration_error`
    (the calibrated defaults)."""

    kernel_mm: float = 2.0  # Tukey width of the residuals
    model_error_mm: float = 0.5  # the model's own error (smallest residual scale)
    correlation_mm: float = 4.0  # length over which errors are correlated
    floor_mm: float = 1.0  # error no rigid pose removes (in quadrature)
    probe_deg: tuple[float, ...] = (8.0, 20.0)  # the restarts' turns
    probe_iterations: int = 12  # their Gauss–Newton steps
    probe_max_points: int = 20000  # their data subsample
    hop_reuse_deg: float = 1.0  # a basin hop under this re-scores the previous restarts' ends
    ambiguity_cost_ratio: float = 1.10  # a settled restart within this of the final cost is another minimum
    tolerance_mm: float = 2.0  # the target error whose probability of not being exceeded is the confidence
    max_predicted_tre_mm: float = 3.0  # above these the result fails
    max_predicted_rotation_deg: float = 5.0  # rotation to a minimum of similar cost, or with the deformation
    max_covariance_rotation_deg: float = 15.0
    retraction_mm: float = 3.0  # the bump an instrument may make (toward the camera)
    retraction_width_mm: float = 7.5
    retraction_radius_mm: float = 4.0  # how far from a contact it may be centred
    basin_hops: int = 3  # at most this many moves to a restart settling under basin_hop_min_gain × the final cost
    basin_hop_min_gain: float = 0.95
    hops_only: bool = False  # the restarts only move the pose: no prediction is reported or gates the result


def tukey_system(T, tree, model_points, model_normals, data_points, kernel_mm: float):
    """The data near the registered surface at *T*: ``(y, n, r, w, c, J)``, the camera-frame model points, normals,
    signed residuals, their Tukey weights, centre and Jacobian (centre and Jacobian None under 20 weighted pairs)."""
    _, y, n, r = next(
        batch_pairs(np.asarray(T, float)[None], tree, model_points, model_normals, data_points, kernel_mm)
    )
    w = tukey_weights(r, kernel_mm)
    if np.count_nonzero(w) < 20:
        return y, n, r, w, None, None
    c = np.average(y, axis=0, weights=w)
    return y, n, r, w, c, plane_jacobian(y, c, n)


def deformation_bias(
    system,
    T,
    target_mri,
    contact_points,
    params: ConfidenceParams | None = None,
    extra_information: np.ndarray | None = None,
) -> dict:
    """Worst-case pose bias from a retraction bump centred on each contact or ``retraction_radius_mm`` from it.

    ``δx = H⁻¹ Jᵀ W δr`` from the normal equations of the :func:`tukey_system` *system* at *T*,
    *extra_information* (6×6 about the same centre, in the surface's units: the occluding contour's) joining
    ``H``; returns the largest ``rotation_deg`` and ``target_mm`` (0 without contacts or data near them) and
    ``n_centres``.
    """
    p = params or ConfidenceParams()
    out = {"rotation_deg": 0.0, "target_mm": 0.0, "n_centres": 0}
    contacts = np.asarray(contact_points, float).reshape(-1, 3)
    y, n, _, w, c, J = system
    if not len(contacts) or J is None:
        return out
    JW = J * w[:, None]
    H = JW.T @ J
    if extra_information is not None:
        H = H + extra_information
    H += 1e-9 * np.trace(H) * np.eye(6)
    # centres on the contacts and on six points of the radius about each (a centre kept out of
    # the fit biases it through the bump's tails only)
    offsets = p.retraction_radius_mm * np.vstack([np.zeros(3), np.eye(3), -np.eye(3)])
    centres = (contacts[:, None, :] + offsets[None, :, :]).reshape(-1, 3)
    toward_camera = -(n @ (y.mean(axis=0) / np.linalg.norm(y.mean(axis=0))))
    d2 = np.sum((y[None, :, :] - centres[:, None, :]) ** 2, axis=2)
    dr = p.retraction_mm * np.exp(-d2 / (2.0 * p.retraction_width_mm**2)) * toward_camera[None, :]
    X = np.linalg.solve(H, JW.T @ dr.T)  # (6, centres)
    lever = apply_transform(T, np.asarray(target_mri, float)) - c
    rot = np.degrees(np.linalg.norm(X[:3], axis=0))
    tgt = np.linalg.norm(np.cross(X[:3].T, lever) + X[3:].T, axis=1)
    out.update(rotation_deg=float(rot.max()), target_mm=float(tgt.max()), n_centres=int(len(centres)))
    return out


def _residual_variance(r, data_spacing_mm: float, p: ConfidenceParams):
    """Residual scale, N_eff and the variance per residual of the pose covariance."""
    s = robust_sd(r)
    n_eff = max(6.0, len(r) * data_spacing_mm**2 / p.correlation_mm**2)
    # Independent measurement noise averages over every pair; the model's own error (and the
    # deformation) is correlated over correlation_mm, so it averages over N_eff patches only.
    return s, n_eff, s**2 + p.model_error_mm**2 * (len(r) / n_eff)


def _contour_information(T, contour, m, nrm, c, surface_variance: float, p: ConfidenceParams):
    """The occluding contour's information about the pose (6×6 about *c*, in the units of surface residuals of
    *surface_variance*) and its figures; None and {} without a contour."""
    rows = None if contour is None else contour.evaluate(T, m, nrm)[1]
    if rows is None:
        return None, ({} if contour is None else {"contour_pairs": 0})
    y, g, r, w = rows
    variance = contour.variance(r[w > 0], p.model_error_mm, p.correlation_mm)
    J = plane_jacobian(y, c, g)
    H = (J * w[:, None]).T @ J * (surface_variance / variance)
    return H, {"contour_pairs": int(np.count_nonzero(w)), "contour_residual_scale_mm": robust_sd(r[w > 0])}


def _covariance_error(H, variance: float, c, target_cam) -> tuple[float, float]:
    """90 % error at the target and in rotation from the pose covariance (*variance* per residual)."""
    cov = variance * np.linalg.pinv(H + 1e-9 * np.trace(H) * np.eye(6))
    lever = target_cam - c
    Jt = np.hstack([-skew(lever), np.eye(3)])  # δtarget = ω × lever + δt
    cov_t = Jt @ cov @ Jt.T
    cov_tre = K90_3D * float(np.sqrt(max(np.trace(cov_t), 0.0)))
    cov_rot = K90_3D * float(np.degrees(np.sqrt(max(np.trace(cov[:3, :3]), 0.0))))
    return cov_tre, cov_rot


def predict_registration_error(
    T: np.ndarray,
    model_points: np.ndarray,
    model_normals: np.ndarray,
    data_points: np.ndarray,
    target_mri: np.ndarray,
    *,
    data_spacing_mm: float = 2.0,
    probe: bool = True,
    contact_points: np.ndarray | None = None,
    params: ConfidenceParams | None = None,
    previous_probes: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    index: ModelIndex | None = None,
    contour=None,
    alternatives=None,
) -> dict:
    """Predicted error at *target_mri* (LPS mm) of the final pose *T* (see the module docstring).

    Parameters
    ----------
    T, model_points, model_normals, data_points
        ``T_mri_to_camera`` (rigid, or similarity at its scale); the model (LPS mm, at the scale of *T*) with
        outward unit normals; the data the final fit used (camera mm, voxel means of *data_spacing_mm*).
    probe, contact_points
        Run the ambiguity restarts; ``(K, 3)`` camera mm, the tissue under the jaws, or None (no instruments).
    params, previous_probes, index, contour
        :class:`ConfidenceParams`; the ``best_probe`` ``ends, settled, losses`` of a prediction within
        ``hop_reuse_deg`` of *T* (re-scored); a prebuilt :class:`~._cloud.ModelIndex`; a
        :class:`~._contour.ContourTerm` whose information joins ``H`` (None: the surface alone).
    alternatives
        Poses known to be other minima (a rejected polish's end): scored like settled restarts for the
        ambiguity, listed in ``alternatives``, never the ``best_probe``.

    Returns
    -------
    dict
        ``predicted_tre_mm``, ``predicted_rotation_deg``, ``confidence`` and their parts (``covariance_*``,
        ``ambiguity_*``, ``deformation_*``, ``n_pairs``, ``n_effective``, ``residual_scale_mm``, ``probes``,
        ``best_probe``: the lowest-cost restart that settled; ``contour_*`` with a contour).
    """
    p = params or ConfidenceParams()
    T, m, nrm, d = (np.asarray(a, float) for a in (T, model_points, model_normals, data_points))
    tree = ModelIndex(m, reach=1.5 * p.kernel_mm) if index is None else index  # far data skipped
    target_cam = apply_transform(T, np.asarray(target_mri, float))
    system = tukey_system(T, tree, m, nrm, d, p.kernel_mm)
    _, _, r, w, c, J = system
    if J is not None:
        H, r = (J * w[:, None]).T @ J, r[w > 0]
    out: dict = {"n_pairs": int(len(r))}
    if J is None:
        why, inf = "too few data points near the registered surface", float("inf")
        return {**out, "predicted_tre_mm": inf, "predicted_rotation_deg": inf, "confidence": 0.0, "reason": why}
    s, n_eff, variance = _residual_variance(r, data_spacing_mm, p)
    H_contour, contour_info = _contour_information(T, contour, m, nrm, c, variance, p)
    H = H if H_contour is None else H + H_contour
    out.update(contour_info)
    cov_tre, cov_rot = _covariance_error(H, variance, c, target_cam)
    amb_tre, amb_rot, probes = 0.0, 0.0, []
    if probe:
        amb_tre, amb_rot, probes, out["best_probe"], scored = probe_minima(
            T, tree, m, nrm, d, H, c, target_mri, target_cam, p, previous_probes, contour, alternatives
        )
        if scored is not None:
            out["alternatives"] = scored
    deform = {"rotation_deg": 0.0, "target_mm": 0.0, "n_centres": 0}
    if contact_points is not None:
        deform = deformation_bias(system, T, target_mri, contact_points, p, H_contour)
    # the deformation no rigid pose follows (floor) and the bias of an unseen retraction add in quadrature
    predicted_tre = float(np.sqrt(max(cov_tre, amb_tre) ** 2 + deform["target_mm"] ** 2 + p.floor_mm**2))
    predicted_rot = float(np.hypot(max(cov_rot, amb_rot), deform["rotation_deg"]))
    confidence = chi2_3_cdf((p.tolerance_mm * K90_3D / max(predicted_tre, 1e-12)) ** 2)
    out.update(
        predicted_tre_mm=predicted_tre, predicted_rotation_deg=predicted_rot, confidence=confidence,
        covariance_tre_mm=cov_tre, covariance_rotation_deg=cov_rot, ambiguity_tre_mm=amb_tre,
        ambiguity_rotation_deg=amb_rot, deformation_rotation_deg=deform["rotation_deg"],
        deformation_tre_mm=deform["target_mm"], n_effective=float(n_eff), residual_scale_mm=s, probes=probes,
    )  # fmt: skip
    return out


def chi2_3_cdf(x: float) -> float:
    """CDF of χ² with 3 degrees of freedom, in closed form (importing scipy.stats costs ~1 s)."""
    if not x > 0:
        return 0.0
    if not np.isfinite(x):
        return 1.0
    return float(math.erf(math.sqrt(x / 2.0)) - math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0))
