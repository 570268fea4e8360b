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

from dataclasses import asdict, dataclass

import numpy as np

from ..transforms import apply_transform, make_transform, rotation_angle_deg
from ._cloud import ModelIndex
from ._step import apply_step, plane_jacobian, rotvec_matrix

WORKERS = 1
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

    def to_dict(self) -> dict:
        return asdict(self)


def _pairs(T, tree, model_points, model_normals, data_points, kernel_mm):
    """Data near the registered surface: camera-frame model points, normals, signed residuals."""
    R, t = T[:3, :3], T[:3, 3]
    dist, j = tree.query((data_points - t) @ R, k=1, distance_upper_bound=1.5 * kernel_mm)
    ok = np.isfinite(dist)
    y = model_points[j[ok]] @ R.T + t
    n = model_normals[j[ok]] @ R.T
    facing = np.einsum("ij,ij->i", n, -y) > 0.0
    y, n, d = y[facing], n[facing], data_points[ok][facing]
    r = np.einsum("ij,ij->i", d - y, n)
    return y, n, r


def _batch_pairs(Ts, tree, model_points, model_normals, data_points, kernel_mm):
    """Each data point paired at each of *K* poses in one tree query (both cores).

    Returns ``y, n`` (K, N, 3) camera-frame model points and normals, ``r`` (K, N) signed
    residuals and ``paired`` (K, N): a facing model point within ``1.5 · kernel_mm``.
    """
    K, N = len(Ts), len(data_points)
    q = np.concatenate([(data_points - T[:3, 3]) @ T[:3, :3] for T in Ts])
    dist, j = tree.query(q, k=1, distance_upper_bound=1.5 * kernel_mm, workers=WORKERS)
    ok = np.isfinite(dist).reshape(K, N)
    j = np.where(ok.reshape(-1), j, 0).reshape(K, N)
    Rt, t = Ts[:, :3, :3].transpose(0, 2, 1), Ts[:, :3, 3]
    y = model_points[j] @ Rt + t[:, None, :]
    n = model_normals[j] @ Rt
    paired = ok & (np.einsum("kni,kni->kn", n, y) < 0.0)
    r = np.einsum("kni,kni->kn", data_points[None] - y, n)
    return y, n, r, paired


def _tukey_weights(r: np.ndarray, paired: np.ndarray, kernel_mm: float) -> np.ndarray:
    u = np.abs(r) / kernel_mm
    return np.where(paired & (u < 1.0), (1.0 - u * u) ** 2, 0.0)


def point_losses(Ts, tree, model_points, model_normals, data_points, kernel_mm: float) -> np.ndarray:
    """Tukey loss (0–1) of every data point at each pose of *Ts* (K, 4, 4) → (K, N); 1 where unpaired."""
    _, _, r, paired = _batch_pairs(np.asarray(Ts, float), tree, model_points, model_normals, data_points, kernel_mm)
    u2 = np.minimum((r / kernel_mm) ** 2, 1.0)
    return np.where(paired, 1.0 - (1.0 - u2) ** 3, 1.0)


def cost_ratio(loss_a: np.ndarray, loss_b: np.ndarray) -> float:
    """Cost of pose b relative to pose a on the data either explains (loss < 1 at a or b).

    The data neither pose explains (other tissue) would only dilute the comparison.
    """
    used = (loss_a < 1.0) | (loss_b < 1.0)
    if not used.any():
        return 1.0
    return float((loss_b[used].sum() + 1.0) / (loss_a[used].sum() + 1.0))


def pose_information(T, tree, model_points, model_normals, data_points, kernel_mm: float):
    """Information matrix (6×6, rotation about the pairs' centre then translation), residuals, centre."""
    y, n, r = _pairs(T, tree, model_points, model_normals, data_points, kernel_mm)
    u = np.abs(r) / kernel_mm
    w = np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)
    if np.count_nonzero(w) < 20:
        return None, r, None
    c = np.average(y, axis=0, weights=w)
    J = plane_jacobian(y, c, n)
    H = (J * w[:, None]).T @ J
    return H, r[w > 0], c


def refit_point_to_plane(
    Ts, tree, model_points, model_normals, data_points, kernel_mm: float, iterations: int = 8, max_step_deg: float = 4.0
):
    """A few Tukey point-to-plane Gauss–Newton steps from each pose of *Ts* (K, 4, 4), all at once.

    The light version of :func:`ralpmr.register.fuzzy.refine_point_to_plane` the ambiguity
    probes use: the same residuals as the information matrix, no kernel schedule.  The
    restarts are independent: each step pairs every still-moving start's data in one tree
    query and solves the *K* normal equations together (the step of
    :func:`ralpmr.register._step.point_to_plane_step`, per start).  A start stops once its
    step is under 0.05° / 0.05 mm (*settled*) or fewer than 20 pairs carry weight.

    Returns
    -------
    (T, settled)
        ``(K, 4, 4)`` end poses and ``(K,)`` booleans.
    """
    T = np.array(Ts, dtype=float).reshape(-1, 4, 4)
    settled = np.zeros(len(T), dtype=bool)
    moving = np.arange(len(T))
    eye = np.eye(6)
    for _ in range(iterations):
        if not len(moving):
            break
        y, n, r, paired = _batch_pairs(T[moving], tree, model_points, model_normals, data_points, kernel_mm)
        w = _tukey_weights(r, paired, kernel_mm)
        alive = np.count_nonzero(w, axis=1) >= 20
        moving, y, n, r, w = moving[alive], y[alive], n[alive], r[alive], w[alive]
        if not len(moving):
            break
        c = np.einsum("kn,kni->ki", w, y) / w.sum(axis=1)[:, None]
        J = plane_jacobian(y, c[:, None, :], n)
        JW = J * w[:, :, None]
        H = JW.transpose(0, 2, 1) @ J
        # Levenberg damping, as point_to_plane_step: loose directions take no large steps on noise
        diag = np.diagonal(H, axis1=1, axis2=2)
        H = H + 1e-2 * diag[:, :, None] * eye + 1e-9 * np.trace(H, axis1=1, axis2=2)[:, None, None] * eye
        x = np.linalg.solve(H, JW.transpose(0, 2, 1) @ r[:, :, None])[:, :, 0]
        angle = np.linalg.norm(x[:, :3], axis=1)
        x[:, :3] *= np.minimum(1.0, np.radians(max_step_deg) / np.maximum(angle, 1e-300))[:, None]
        for i, k in enumerate(moving):
            T[k] = apply_step(T[k], c[i], x[i])
        done = (angle < np.radians(0.05)) & (np.linalg.norm(x[:, 3:], axis=1) < 0.05)
        settled[moving[done]] = True
        moving = moving[~done]
    return T, settled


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
    y, n, r = _pairs(T, tree, model_points, model_normals, data_points, p.kernel_mm)
    u = np.abs(r) / p.kernel_mm
    w = np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)
    if np.count_nonzero(w) < 20:
        return out
    c = np.average(y, axis=0, weights=w)
    J = plane_jacobian(y, c, n)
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


def _covariance_error(H, r, c, target_cam, data_spacing_mm: float, p: ConfidenceParams):
    """90 % error at the target and in rotation from the pose covariance; the residual scale; N_eff."""
    s = 1.4826 * float(np.median(np.abs(r)))
    n_eff = max(6.0, len(r) * data_spacing_mm**2 / p.correlation_mm**2)
    # Independent measurement noise averages over every pair; the model's own error (and the
    # deformation) is correlated over correlation_mm, so it averages over N_eff patches only.
    variance = s**2 + p.model_error_mm**2 * (len(r) / n_eff)
    cov = variance * np.linalg.pinv(H + 1e-9 * np.trace(H) * np.eye(6))
    lever = target_cam - c
    Jt = np.hstack([-_skew(lever), np.eye(3)])  # δtarget = ω × lever + δt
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
    s = 1.4826 * float(np.median(np.abs(r_fit)))
    n_eff = max(6.0, len(r_fit) * spacing**2 / p.correlation_mm**2)
    variance = s**2 + p.model_error_mm**2 * (len(r_fit) / n_eff)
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


def _probe_starts(T, H, c, p: ConfidenceParams) -> np.ndarray:
    """The final pose turned by ±``probe_deg`` about the two loosest rotation axes of *H* → (K, 4, 4).

    Each turn comes with the translation that best goes with it (the Schur complement of the
    translation block): a roll of a smooth gland couples with a slide.
    """
    coupling = -np.linalg.pinv(H[3:, 3:]) @ H[3:, :3]
    S = H[:3, :3] + H[:3, 3:] @ coupling
    _, evecs = np.linalg.eigh(0.5 * (S + S.T))
    angles = (p.probe_deg,) if np.isscalar(p.probe_deg) else tuple(p.probe_deg)
    starts = []
    for axis, sign, angle in ((a, sg, ang) for ang in angles for a in evecs[:, :2].T for sg in (1.0, -1.0)):
        omega = sign * np.radians(angle) * axis
        Rp = rotvec_matrix(omega)
        starts.append(make_transform(Rp, c - Rp @ c + coupling @ omega) @ T)
    return np.array(starts)


def _probe_minima(T, tree, m, nrm, d, H, c, target_mri, target_cam, p: ConfidenceParams, previous=None):
    """Restarts about the loosest axes: the ambiguity at the target and in rotation, each probe, the best one.

    *previous* (``(ends, settled)`` of the restarts about a pose less than ``hop_reuse_deg``
    from *T*, after a small basin hop) re-scores those ends against *T* instead of restarting:
    restarts turned ±8° and ±20° about nearly the same axes reach the same minima.
    """
    # an even subsample bounds the restarts' cost on very dense data
    dp = d[:: max(1, len(d) // p.probe_max_points)]
    if previous is None:
        starts = _probe_starts(T, H, c, p)
        ends, settled = refit_point_to_plane(starts, tree, m, nrm, dp, p.kernel_mm, iterations=p.probe_iterations)
    else:
        ends, settled = previous
    both = point_losses(np.concatenate([T[None], ends]), tree, m, nrm, dp, p.kernel_mm)
    loss0, losses = both[0], both[1:]
    amb_tre, amb_rot, probes = 0.0, 0.0, []
    best_ratio, best_T = np.inf, None
    target = np.asarray(target_mri, float)
    for T_end, ok, loss in zip(ends, settled, losses):
        ratio = cost_ratio(loss0, loss)
        tre = float(np.linalg.norm(apply_transform(T_end, target) - target_cam))
        rot = rotation_angle_deg(T_end[:3, :3], T[:3, :3])
        probes.append(
            {"cost_ratio": round(ratio, 4), "tre_mm": round(tre, 3), "rotation_deg": round(rot, 3), "settled": bool(ok)}
        )
        # only a restart that settled is another minimum (one still sliding is on a slope)
        if ok and ratio <= p.ambiguity_cost_ratio:
            amb_tre, amb_rot = max(amb_tre, tre), max(amb_rot, rot)
        if ratio < best_ratio:
            best_ratio, best_T = ratio, T_end
    best = {"cost_ratio": float(best_ratio), "T": best_T, "ends": ends, "settled": settled}
    return amb_tre, amb_rot, probes, best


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
    previous_probes: tuple[np.ndarray, np.ndarray] | None = None,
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
        ``(K, 3)`` camera mm: the tissue under the instruments' jaws (where a retraction may
        deform it), or None (no instruments: no deformation term).
    params
        :class:`ConfidenceParams`.
    previous_probes
        ``(ends, settled)`` of the restarts of a prediction at a pose within ``hop_reuse_deg``
        of *T* (``best_probe`` of that prediction): re-scored against *T* instead of restarting.
    index
        A prebuilt :class:`ralpmr.register._cloud.ModelIndex` of *model_points* (else one is built).

    Returns
    -------
    dict
        ``predicted_tre_mm``, ``predicted_rotation_deg``, ``confidence`` and the parts:
        ``covariance_tre_mm``, ``covariance_rotation_deg``, ``ambiguity_tre_mm``,
        ``ambiguity_rotation_deg``, ``n_pairs``, ``n_effective``, ``residual_scale_mm``,
        ``deformation_rotation_deg``, ``deformation_tre_mm`` (:func:`deformation_bias`), ``probes``
        (each restart's change and cost ratio), ``best_probe`` (the lowest-cost restart's ``T``
        and cost ratio: below 1, the final pose was not the best minimum; and every restart's
        ``ends`` and ``settled``).
    """
    p = params or ConfidenceParams()
    T = np.asarray(T, float)
    m = np.asarray(model_points, float)
    nrm = np.asarray(model_normals, float)
    d = np.asarray(data_points, float)
    tree = ModelIndex(m, reach=1.5 * p.kernel_mm) if index is None else index  # far data skipped
    target_cam = apply_transform(T, np.asarray(target_mri, float))
    H, r, c = pose_information(T, tree, m, nrm, d, p.kernel_mm)
    out: dict = {"n_pairs": int(len(r))}
    if H is None:
        inf = float("inf")
        reason = "too few data points near the registered surface"
        return {**out, "predicted_tre_mm": inf, "predicted_rotation_deg": inf, "confidence": 0.0, "reason": reason}
    cov_tre, cov_rot, s, n_eff = _covariance_error(H, r, c, target_cam, data_spacing_mm, p)
    amb_tre, amb_rot, probes = 0.0, 0.0, []
    if probe:
        amb_tre, amb_rot, probes, out["best_probe"] = _probe_minima(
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


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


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
