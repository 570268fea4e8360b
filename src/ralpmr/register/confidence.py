"""How wrong can a surface registration be?  Predicted target error and confidence.

A registration to a partial, deformed view can settle on a pose that fits the visible
surface well and is still wrong: a smooth gland seen from the front pins its roll and
slide only weakly, and what pins them (the outline, other structures) may be hidden by fat
and instruments.  :func:`predict_registration_error` estimates, for the final pose, the
error at a target point (the tumour) from two things:

1. **The pose covariance of the final fit.**  The information matrix ``H = Σ Jᵢᵀ Jᵢ`` of the
   robust point-to-plane residuals on the data near the registered surface (the polish's
   residuals: ``Jᵢ = [(yᵢ − c) × nᵢ, nᵢ]``) gives ``Σ = (s² + e² · N / N_eff) H⁻¹``, with ``s``
   the robust residual scale (independent noise), ``e = model_error_mm`` the model's own error
   and the deformation, correlated over ``L = correlation_mm`` and so averaging over
   ``N_eff = N · spacing² / L²`` patches only.  Directions the surface leaves loose (near-zero eigenvalues) get a large
   variance, which is what a roll about the long axis of a gland seen through a window is.
2. **Distinct minima of similar cost.**  The fit is restarted from the final pose turned
   by ±``probe_deg`` about the two loosest rotation axes of ``H``; a restart that settles
   on a pose with a cost within ``ambiguity_cost_ratio`` of the final one and far from it
   is an alternative the data cannot rule out: its distance at the target counts in full.

3. **Deformation under the instruments.**  An instrument pressing on or pulling the tissue
   makes a local bump of a few mm that the rigid fit absorbs by turning the whole model; every
   restart returns to that biased pose and the residuals stay small, so neither 1. nor 2. sees
   it.  Where the view shows instruments (*contact_points*: the tissue under their tips), the
   linearised bias of the final fit is computed for a Gaussian bump of ``retraction_mm``
   (width ``retraction_width_mm``, toward the camera) centred on the tissue within
   ``retraction_radius_mm`` of each contact: ``δx = H⁻¹ Jᵀ W δr``.  Its worst case, at the
   rotation and at the target, is added in quadrature.

``predicted_tre_mm = max(k · sqrt(trace Σ_target), spread_at_target) ⊕ deformation ⊕ floor`` (``k`` = 2.5,
the 90 % radius of a 3D Gaussian; ``⊕`` adds in quadrature a floor for the deformation no
rigid pose can follow), likewise ``predicted_rotation_deg``.  ``confidence`` is the
probability, under that Gaussian, that the target error is below ``tolerance_mm`` (2 mm):
``P(χ²₃ < (2.5 · tolerance / predicted)²)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..transforms import apply_transform, rotation_angle_deg
from ._cloud import ModelIndex
from ._probes import batch_pairs, cost_ratio, point_losses, probe_minima, refit_point_to_plane
from ._step import plane_jacobian, robust_sd, skew, tukey_weights

#: 90 % radius of a standard 3D Gaussian (sqrt of the χ²₃ 0.9 quantile).
K90_3D = 2.5003


@dataclass
class ConfidenceParams:
    """Settings of :func:`predict_registration_error` (the calibrated defaults).

    Attributes
    ----------
    kernel_mm
        Tukey width of the residuals the information matrix is built from.
    model_error_mm
        Smallest residual scale: the pre-op model's own error and the intra-op deformation.
    correlation_mm
        Length over which stereo and deformation errors are correlated.
    floor_mm
        Error at the target that no rigid pose removes (deformation), added in quadrature.
    probe_deg
        Rotations of the ambiguity restarts about the loosest axes.
    probe_iterations
        Gauss–Newton steps of each restart; one that has not settled by then is not a minimum.
    probe_max_points
        The restarts use an even subsample of about this many data points (by default, all of
        a capture's: a 2500-point subsample made the costs noisy enough to flag a right pose on
        the clean phantom with a "settled" 9.6° restart).
    hop_reuse_deg
        After a basin hop smaller than this, the prediction at the new pose re-scores the
        previous restarts' ends instead of restarting (they began about nearly the same axes).
    ambiguity_cost_ratio
        A settled restart whose cost (on the data either pose explains) is within this ratio of
        the final cost is an alternative minimum.
    tolerance_mm
        The target error the confidence is the probability of staying under.
    max_predicted_tre_mm, max_predicted_rotation_deg, max_covariance_rotation_deg
        Above these the registration is reported failed: the predicted tumour error; the
        rotation to another minimum of similar cost (the fit is ambiguous); the rotation
        covariance alone (looser: with independent noise it is pessimistic, 12° predicted for
        a 1° error on the synthetic gland with 1 mm noise).  ``max_predicted_rotation_deg`` is the
        benchmark's "wrong" limit (5°, as ``max_predicted_tre_mm`` is its 3 mm): a 6° gate let a
        5.03° pose predicted at 5.6° through as ok.  It also bounds the rotation predicted with
        the deformation under the instruments.
    retraction_mm, retraction_width_mm, retraction_radius_mm
        The bump an instrument may make (amplitude toward the camera, Gaussian width) and how
        far from a contact (the tissue under the jaws) it may be centred (the surgical phantom:
        up to 3 mm, 6–9 mm, under the first instrument's jaws).
    estimate_deformation
        Estimate the retraction under the instruments instead of bounding it
        (:mod:`ralpmr.register.nuisance`): a Gaussian displacement field of
        ``nuisance_width_mm`` per contact group, solved with the pose; where every field is
        well determined (SD ≤ ``nuisance_max_sd_mm``, displacement ≤ ``nuisance_max_amplitude_mm``)
        the covariance with the fields marginalised plus the pose's change replaces the
        worst-case term (``docs/registration.md``: on 30 surgical views 1 right and ok, 0 wrong
        but ok, where the worst-case term left 0 right and ok).
    """

    kernel_mm: float = 2.0
    model_error_mm: float = 0.5
    correlation_mm: float = 4.0
    floor_mm: float = 1.0
    probe_deg: tuple[float, ...] = (8.0, 20.0)
    probe_iterations: int = 12
    probe_max_points: int = 20000
    hop_reuse_deg: float = 1.0
    ambiguity_cost_ratio: float = 1.10
    tolerance_mm: float = 2.0
    max_predicted_tre_mm: float = 3.0
    max_predicted_rotation_deg: float = 5.0
    max_covariance_rotation_deg: float = 15.0
    retraction_mm: float = 3.0
    retraction_width_mm: float = 7.5
    retraction_radius_mm: float = 4.0
    estimate_deformation: bool = True
    nuisance_width_mm: float = 7.0
    nuisance_max_sd_mm: float = 1.5
    nuisance_max_amplitude_mm: float = 6.0


def _pairs(T, tree, model_points, model_normals, data_points, kernel_mm):
    """Data near the registered surface: camera-frame model points, normals, signed residuals."""
    _, y, n, r = next(
        batch_pairs(np.asarray(T, float)[None], tree, model_points, model_normals, data_points, kernel_mm)
    )
    return y, n, r


def _tukey_system(T, tree, model_points, model_normals, data_points, kernel_mm: float):
    """Pairs at *T* (y, n, r), their Tukey weights, centre and Jacobian (None, None under 20 weighted pairs)."""
    y, n, r = _pairs(T, tree, model_points, model_normals, data_points, kernel_mm)
    w = tukey_weights(r, kernel_mm)
    if np.count_nonzero(w) < 20:
        return y, n, r, w, None, None
    c = np.average(y, axis=0, weights=w)
    return y, n, r, w, c, plane_jacobian(y, c, n)


def pose_information(T, tree, model_points, model_normals, data_points, kernel_mm: float):
    """Information matrix (6×6, rotation about the pairs' centre then translation), residuals, centre."""
    _, _, r, w, c, J = _tukey_system(T, tree, model_points, model_normals, data_points, kernel_mm)
    if J is None:
        return None, r, None
    return (J * w[:, None]).T @ J, r[w > 0], c


def deformation_bias(
    T,
    tree,
    model_points,
    model_normals,
    data_points,
    target_mri,
    contact_points,
    params: ConfidenceParams | None = None,
) -> dict:
    """Worst-case pose bias of the final fit from a retraction bump near *contact_points*.

    The fit's normal equations at *T* say how a small change ``δr`` of the residuals moves the
    pose: ``δx = H⁻¹ Jᵀ W δr`` (``W`` the Tukey weights).  A bump of ``params.retraction_mm``
    toward the camera, Gaussian of ``params.retraction_width_mm``, centred on each contact and on
    six points ``params.retraction_radius_mm`` from it, gives ``δr``; the largest rotation and
    target displacement over those centres are returned.  When the tissue near the contacts was
    kept out of the fit (:func:`ralpmr.register.visible.deformed_region`), *data_points* no
    longer hold it and only the bump's tails bias the pose.

    Returns
    -------
    dict
        ``rotation_deg``, ``target_mm`` (0 when no contact has data near it) and
        ``n_centres`` (bump centres tried).
    """
    p = params or ConfidenceParams()
    out = {"rotation_deg": 0.0, "target_mm": 0.0, "n_centres": 0}
    contacts = np.asarray(contact_points, float).reshape(-1, 3)
    if not len(contacts):
        return out
    y, n, _, w, c, J = _tukey_system(T, tree, model_points, model_normals, data_points, p.kernel_mm)
    if J is None:
        return out
    JW = J * w[:, None]
    H = JW.T @ J
    H += 1e-9 * np.trace(H) * np.eye(6)
    # The bump may be centred anywhere within the radius of a contact: the contact itself and
    # six points on the radius about it.  The fitted data need not reach them: a bump whose
    # centre was kept out of the fit biases it only through its tails.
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


def _covariance_error(H, r, c, target_cam, data_spacing_mm: float, p: ConfidenceParams):
    """90 % error at the target and in rotation from the pose covariance; the residual scale; N_eff."""
    s, n_eff, variance = _residual_variance(r, data_spacing_mm, p)
    cov = variance * np.linalg.pinv(H + 1e-9 * np.trace(H) * np.eye(6))
    lever = target_cam - c
    Jt = np.hstack([-skew(lever), np.eye(3)])  # δtarget = ω × lever + δt
    cov_t = Jt @ cov @ Jt.T
    cov_tre = K90_3D * float(np.sqrt(max(np.trace(cov_t), 0.0)))
    cov_rot = K90_3D * float(np.degrees(np.sqrt(max(np.trace(cov[:3, :3]), 0.0))))
    return cov_tre, cov_rot, s, n_eff


def _estimated_deformation(
    T, tree, m, nrm, d, contacts, target_mri, target_cam, spacing, ambiguity, p: ConfidenceParams
):
    """The deformation estimated with the pose (:mod:`.nuisance`): Schur-complement error ⊕ the pose's bias."""
    from .nuisance import fit_pose_with_retractions, marginal_rigid_information

    fit = fit_pose_with_retractions(
        T, lambda T_: _pairs(T_, tree, m, nrm, d, p.kernel_mm), contacts,
        kernel_mm=p.kernel_mm, width_mm=p.nuisance_width_mm, prior_mm=p.retraction_mm,
    )  # fmt: skip
    if fit is None:
        return None
    r_fit, c_fit = fit["residuals"], fit["centre"]
    _, _, variance = _residual_variance(r_fit, spacing, p)
    H = fit["H"].copy()
    H[6:, 6:] += (variance / p.retraction_mm**2) * np.eye(len(H) - 6)  # the prior, in the data's units
    tre, rot, _, _ = _covariance_error(marginal_rigid_information(H), r_fit, c_fit, target_cam, spacing, p)
    # a tangential displacement of a smooth surface is barely seen (its prior stays) and barely
    # moves the fit; the field must be determined along the line of sight
    cov_n = (variance * np.linalg.pinv(H))[6:, 6:]
    view = fit["centres"] / np.linalg.norm(fit["centres"], axis=1, keepdims=True)
    sd = np.array(
        [np.sqrt(max(float(v @ cov_n[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] @ v), 0.0)) for k, v in enumerate(view)]
    )
    amp = np.linalg.norm(fit["amplitudes_mm"], axis=1)
    bias_rot = rotation_angle_deg(fit["T"][:3, :3], T[:3, :3])
    bias_tre = float(np.linalg.norm(apply_transform(fit["T"], np.asarray(target_mri, float)) - target_cam))
    ok = bool(sd.max() <= p.nuisance_max_sd_mm and amp.max() <= p.nuisance_max_amplitude_mm)
    # the rigid pose is off by the estimated bias, and uncertain by the marginal covariance
    amb_tre, amb_rot = ambiguity
    pred_tre = float(np.sqrt(max(tre, amb_tre) ** 2 + bias_tre**2 + p.floor_mm**2))
    pred_rot = float(np.hypot(max(rot, amb_rot), bias_rot))
    return {
        "well_determined": ok, "schur_rotation_deg": rot, "schur_tre_mm": tre,
        "bias_rotation_deg": bias_rot, "bias_tre_mm": bias_tre,
        "amplitudes_mm": amp.round(3).tolist(), "amplitude_sd_mm": sd.round(3).tolist(),
        "predicted_tre_mm": pred_tre, "predicted_rotation_deg": pred_rot,
    }  # fmt: skip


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
) -> dict:
    """Predicted error at *target_mri* of the rigid pose *T* (see the module docstring).

    Parameters
    ----------
    T
        The final ``T_mri_to_camera`` (rigid, or similarity at its scale).
    model_points, model_normals, data_points
        The model (LPS mm, at the scale of *T*) with outward unit normals; the data the final
        fit used (camera mm; voxel means of *data_spacing_mm*).
    target_mri
        The point whose error is predicted (the tumour centroid, LPS mm).
    probe
        Restart the fit from the pose turned about its loosest axes (the ambiguity probes).
    contact_points
        ``(K, 3)`` camera mm, the tissue under the jaws (a retraction's place), or None: no instruments.
    params, index
        :class:`ConfidenceParams`; a prebuilt :class:`~ralpmr.register._cloud.ModelIndex` of the model.
    previous_probes
        ``best_probe`` ``ends, settled, losses`` of a prediction within ``hop_reuse_deg`` of *T*: re-scored.

    Returns
    -------
    dict
        ``predicted_tre_mm``, ``predicted_rotation_deg``, ``confidence`` and the parts:
        ``covariance_tre_mm``, ``covariance_rotation_deg``, ``ambiguity_tre_mm``,
        ``ambiguity_rotation_deg``, ``n_pairs``, ``n_effective``, ``residual_scale_mm``,
        ``deformation_rotation_deg``, ``deformation_tre_mm`` (:func:`deformation_bias`), ``probes``
        (each restart's change and cost ratio), ``best_probe`` (the lowest-cost restart's ``T``
        and cost ratio — below 1, the final pose was not the best minimum — and every ``ends``/``settled``/``losses``).
    """
    p = params or ConfidenceParams()
    T, m, nrm, d = (np.asarray(a, float) for a in (T, model_points, model_normals, data_points))
    tree = ModelIndex(m, reach=1.5 * p.kernel_mm) if index is None else index  # far data skipped
    target_cam = apply_transform(T, np.asarray(target_mri, float))
    H, r, c = pose_information(T, tree, m, nrm, d, p.kernel_mm)
    out: dict = {"n_pairs": int(len(r))}
    if H is None:
        why, inf = "too few data points near the registered surface", float("inf")
        return {**out, "predicted_tre_mm": inf, "predicted_rotation_deg": inf, "confidence": 0.0, "reason": why}
    cov_tre, cov_rot, s, n_eff = _covariance_error(H, r, c, target_cam, data_spacing_mm, p)
    amb_tre, amb_rot, probes = 0.0, 0.0, []
    if probe:
        amb_tre, amb_rot, probes, out["best_probe"] = probe_minima(
            T, tree, m, nrm, d, H, c, target_mri, target_cam, p, previous_probes
        )
    deform = {"rotation_deg": 0.0, "target_mm": 0.0, "n_centres": 0}
    if contact_points is not None:
        deform = deformation_bias(T, tree, m, nrm, d, target_mri, contact_points, p)
    # the deformation no rigid pose follows (floor) and the bias of an unseen retraction add in quadrature
    predicted_tre = float(np.sqrt(max(cov_tre, amb_tre) ** 2 + deform["target_mm"] ** 2 + p.floor_mm**2))
    predicted_rot = float(np.hypot(max(cov_rot, amb_rot), deform["rotation_deg"]))
    if contact_points is not None and len(contact_points) and p.estimate_deformation:
        est = _estimated_deformation(
            T, tree, m, nrm, d, contact_points, target_mri, target_cam, data_spacing_mm, (amb_tre, amb_rot), p
        )
        out["estimated_deformation"] = est
        if est is not None and est["well_determined"]:
            predicted_tre, predicted_rot = est["predicted_tre_mm"], est["predicted_rotation_deg"]
    confidence = chi2_3_cdf((p.tolerance_mm * K90_3D / max(predicted_tre, 1e-12)) ** 2)
    out.update(
        predicted_tre_mm=predicted_tre, predicted_rotation_deg=predicted_rot, confidence=confidence,
        covariance_tre_mm=cov_tre, covariance_rotation_deg=cov_rot, ambiguity_tre_mm=amb_tre,
        ambiguity_rotation_deg=amb_rot, deformation_rotation_deg=deform["rotation_deg"],
        deformation_tre_mm=deform["target_mm"], n_effective=float(n_eff), residual_scale_mm=s, probes=probes,
    )  # fmt: skip
    return out


def chi2_3_cdf(x: float) -> float:
    """CDF of χ² with 3 degrees of freedom (closed form; scipy.stats costs ~1 s to import)."""
    import math

    if not x > 0:
        return 0.0
    if not np.isfinite(x):
        return 1.0
    return float(math.erf(math.sqrt(x / 2.0)) - math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0))


__all__ = [
    "ConfidenceParams",
    "predict_registration_error",
    "deformation_bias",
    "refit_point_to_plane",
    "point_losses",
    "cost_ratio",
    "pose_information",
    "chi2_3_cdf",
    "K90_3D",
]
