"""The last stages of :func:`ralpmr.register.fuzzy.register_surface`: confidence, report and the failure gate."""

from __future__ import annotations

from functools import partial
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from ..transforms import R_LPS_TO_CAMERA_PRIOR, make_transform, rotation_angle_deg, transform_scale
from ._cloud import surface_residuals
from .confidence import predict_registration_error
from .options import RegistrationOptions
from .prior import camera_facing
from .result import RegistrationResult, residual_summary

if TYPE_CHECKING:
    from ._prepare import Problem
    from .fuzzy import FuzzyFit


def confidence_stage(
    T_best,
    prob: Problem,
    wide,
    structures,
    target_mri,
    contact_points,
    opts: RegistrationOptions,
    contour=None,
    rejected_polish=None,
) -> tuple[np.ndarray, dict]:
    """Predict the error of the final pose, moving it when a restart finds a clearly lower cost.

    *structures*: the prostate with the context (:func:`~.fuzzy.fit_structures`).  A restart settling under
    ``basin_hop_min_gain`` × the final cost moves the pose there and the prediction is redone, at most
    ``basin_hops`` times (listed in the prediction's ``basin_hops``; with ``hops_only`` they are all it holds).
    *rejected_polish*: where the last polish stage went when it was rejected (:func:`~.fuzzy.polish_stage`);
    it is another minimum, weighed by the prediction like a settled restart (never hopped to: the polish's
    own limits rejected it).
    """
    co = opts.confidence
    scale_b = transform_scale(T_best)
    conf_m, index = structures.at(scale_b)
    S_b = make_transform(np.eye(3) * scale_b, np.zeros(3))
    target = prob.m.mean(axis=0) if target_mri is None else np.asarray(target_mri, dtype=float).reshape(3)
    predict = partial(
        predict_registration_error,
        data_spacing_mm=opts.polish.voxel_mm,
        probe=opts.polish.enabled,
        contact_points=contact_points,
        params=co,
        index=index,
        contour=contour,
    )
    hops: list[dict] = []
    prediction: dict = {}
    previous = None
    for _ in range(1 + max(0, co.basin_hops)):
        if co.hops_only and len(hops) >= co.basin_hops:
            break  # this prediction could move the pose no further
        rigid_b = T_best @ np.linalg.inv(S_b)
        alternatives = None if rejected_polish is None or hops else [rejected_polish @ np.linalg.inv(S_b)]
        prediction = predict(
            rigid_b,
            conf_m,
            structures.normals,
            wide,
            target * scale_b,
            previous_probes=previous,
            alternatives=alternatives,
        )
        best = prediction.pop("best_probe", None)
        if best is None or best["cost_ratio"] > co.basin_hop_min_gain or len(hops) >= co.basin_hops:
            break  # (a best probe without a pose has an infinite cost ratio)
        # A restart settled on a clearly lower cost: the final pose was a local minimum.
        T_new = best["T"] @ S_b
        change = rotation_angle_deg(T_new[:3, :3], T_best[:3, :3])
        hops.append({"cost_ratio": best["cost_ratio"], "change_deg": change})
        # a small hop stays in the basin the restarts began about: their ends are re-scored, not rerun
        previous = (best["ends"], best["settled"], best["losses"]) if change <= co.hop_reuse_deg else None
        T_best = T_new
    if co.hops_only:
        return T_best, {"basin_hops": hops}
    prediction["basin_hops"] = hops
    return T_best, prediction


def report(T_best, prob: Problem, fit: FuzzyFit, nonrigid, opts: RegistrationOptions) -> RegistrationResult:
    """The result at *T_best*: residuals of the data used (≤ 20 000) against the full model, and coverage."""
    m, n, d = prob.m, prob.n, prob.d
    d_eval = d if len(d) <= 20000 else d[prob.rng.choice(len(d), 20000, replace=False)]
    res = surface_residuals(T_best, m, n, d_eval)
    s = transform_scale(T_best)
    y = m @ T_best[:3, :3].T + T_best[:3, 3]
    vis = camera_facing(y, n @ (T_best[:3, :3] / s).T, opts.objective.facing_min_cos) & (prob.footprint.weight(y) > 0.5)
    if vis.any():
        # only "a data point nearer than the threshold" counts: a bounded search on a tree built
        # for one query (no balancing, no node compaction) answers it exactly, 3-5x cheaper
        data_tree = cKDTree(d_eval, balanced_tree=False, compact_nodes=False)
        dist_cov, _ = data_tree.query(y[vis], k=1, distance_upper_bound=opts.inlier_threshold_mm)
        coverage = float(np.mean(dist_cov < opts.inlier_threshold_mm))
    else:
        coverage = 0.0
    extras = {**fit.diagnostics, "final_cost": float(fit.cost), "n_visible_model": int(vis.sum())}
    if prob.cp is not None:
        extras["inlier_fraction_with_context"] = _inlier_fraction_with_context(T_best, prob, d_eval, opts)
    return RegistrationResult(
        status="ok",
        reason="",
        T_mri_to_camera=T_best,
        **residual_summary(res, opts.inlier_threshold_mm),
        coverage=coverage,
        residuals_mm=res.astype(np.float32),
        scale=s,
        n_starts=int(fit.diagnostics["levels"][0]["starts"]),
        converged=fit.converged,
        n_data_used=len(d),
        n_dropped_nan=prob.n_nan,
        extras=extras,
        nonrigid=nonrigid,
    )


def _inlier_fraction_with_context(T_best, prob: Problem, d_eval: np.ndarray, opts: RegistrationOptions) -> float:
    """Share of *d_eval* within the inlier threshold of the prostate or of a context structure at *T_best*.

    The structures were fitted with the gland (the context stage): the tissue they explain is explained by the
    model, not an outlier of it.  ``inlier_fraction`` (the prostate alone) stays the figure every registration
    reports (:func:`~.result.residual_summary`).
    """
    m = np.concatenate([prob.m, prob.cp])
    n = np.concatenate([prob.n, prob.cn])
    r = surface_residuals(T_best, m, n, d_eval, below_mm=opts.inlier_threshold_mm)
    return float(np.mean(r < opts.inlier_threshold_mm)) if len(r) else 0.0


def _confidence_reasons(result: RegistrationResult, prediction: dict, opts: RegistrationOptions) -> list[str]:
    """Copy the prediction onto *result*; the reasons it gives to fail it."""
    cp_ = opts.confidence
    result.confidence = prediction["confidence"]
    result.predicted_tre_mm = prediction["predicted_tre_mm"]
    result.predicted_rotation_deg = prediction["predicted_rotation_deg"]
    result.extras["confidence"] = {
        k: v for k, v in prediction.items() if k not in ("confidence", "predicted_tre_mm", "predicted_rotation_deg")
    }
    if not result.predicted_tre_mm <= cp_.max_predicted_tre_mm:
        minima = prediction.get("ambiguity_tre_mm", 0) >= prediction.get("covariance_tre_mm", 0)
        why = " (distinct minima of similar cost)" if minima else " (pose poorly constrained)"
        return [f"predicted tumour error {result.predicted_tre_mm:.1f} mm > {cp_.max_predicted_tre_mm:g} mm" + why]
    if (
        prediction.get("deformation_rotation_deg", 0.0) > 1.0
        and not result.predicted_rotation_deg <= cp_.max_predicted_rotation_deg
    ):
        # The fit may have absorbed a retraction under an instrument by turning the model.
        return [
            f"gland deformed under an instrument: rigid pose unreliable (predicted rotation "
            f"error {result.predicted_rotation_deg:.1f}° > {cp_.max_predicted_rotation_deg:g}°)"
        ]
    amb_rot, cov_rot = prediction.get("ambiguity_rotation_deg", 0.0), prediction.get("covariance_rotation_deg", 0.0)
    if not (amb_rot <= cp_.max_predicted_rotation_deg and cov_rot <= cp_.max_covariance_rotation_deg):
        ambiguous = amb_rot > cp_.max_predicted_rotation_deg
        limit = cp_.max_predicted_rotation_deg if ambiguous else cp_.max_covariance_rotation_deg
        why = " (ambiguous fit: distinct minima of similar cost)" if ambiguous else " (pose poorly constrained)"
        return [f"predicted rotation error {result.predicted_rotation_deg:.1f}° > {limit:g}°" + why]
    return []


def gate(
    result: RegistrationResult,
    prediction: dict,
    reconstruction_flags,
    opts: RegistrationOptions,
    similarity: bool,
) -> None:
    """Fail *result* (in place, with every reason in one line) when it is implausible."""
    acc = opts.acceptance
    if opts.confidence.hops_only:  # a pose-only fit: the prediction holds its basin hops alone
        result.extras["confidence"] = prediction
    reasons = [] if opts.confidence.hops_only else _confidence_reasons(result, prediction, opts)
    flags = [str(f) for f in (reconstruction_flags or [])]
    if flags:
        reasons.append("reconstruction flagged: " + ", ".join(flags))
    if not result.converged:
        reasons.append("optimisation did not converge")
    if not np.isfinite(result.mean_residual_mm) or result.mean_residual_mm > acc.max_mean_residual_mm:
        reasons.append(f"mean residual {result.mean_residual_mm:.2f} mm > {acc.max_mean_residual_mm} mm")
    # with context structures, the tissue they explain counts (most of a surgical view is not gland)
    with_context = "inlier_fraction_with_context" in result.extras
    inliers = result.extras["inlier_fraction_with_context"] if with_context else result.inlier_fraction
    if inliers < acc.min_inlier_fraction:
        what = "inlier fraction (with context)" if with_context else "inlier fraction"
        reasons.append(f"{what} {inliers:.2f} < {acc.min_inlier_fraction}")
    if result.coverage < acc.min_coverage:
        reasons.append(f"coverage {result.coverage:.2f} < {acc.min_coverage}")
    s = result.scale
    prior_dev = rotation_angle_deg(result.T_mri_to_camera[:3, :3] / s, R_LPS_TO_CAMERA_PRIOR)
    result.extras["rotation_from_view_prior_deg"] = prior_dev
    if prior_dev > acc.max_prior_deviation_deg:
        reasons.append(
            f"rotation {prior_dev:.0f}° away from the RALP view prior (> {acc.max_prior_deviation_deg:.0f}°)"
        )
    if similarity and not (acc.scale_limits[0] <= s <= acc.scale_limits[1]):
        reasons.append(f"scale {s:.3f} outside {acc.scale_limits}")
    if reasons:
        result.fail("; ".join(reasons))
