"""Registration of a surgical view: only the tissue that is seen, every structure that is seen.

:func:`register_view` (the capture's, between the reconstruction and the scene) keeps masked pixels and the tissue
next to an instrument out of the fit, fails a view with (almost) no tissue before any fit, registers the prostate
with the other visible structures as context and the tumour as target, and fails a pose whose prostate meets the
stereo surface over less than ``min_prostate_fraction`` of the image (``docs/registration.md``, "Surgical views").
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import partial

import numpy as np
from scipy.spatial import cKDTree

from ..transforms import rotation_angle_deg
from ._cloud import ModelIndex, surface_residuals
from ._contour import ContourTerm, depth_edges
from ._prepare import ModelMemo, closed_model, memo_context
from .fuzzy import CONTEXT_ORGANS, RegistrationOptions, fit_structures, register_surface
from .result import INLIER_THRESHOLD_MM, RegistrationResult, failed_result

#: Pre-op structures used as context when their points exist (visible at the prostate in RALP).
VISIBLE_STRUCTURES = CONTEXT_ORGANS


@dataclass
class ViewOptions:
    """Settings of :func:`register_view`."""

    min_prostate_fraction: float = 0.10  # share of the image the registered prostate must meet
    not_visible_fraction: float = 0.02  # below this share of tissue (or prostate): "not visible"
    context_max_change_deg: float = 25.0  # how far the context stage may move the pose (it pins a partial view's roll)
    context_max_change_mm: float = 10.0
    deformed_radius_mm: float = 10.0  # tissue this near the tissue under a tip is left out of the local fit (0: kept)
    contact_ring_px: float = 80.0  # radius (px at 1280 px width) of the tissue whose depth is a tip's
    jaw_mm: float = 12.0  # distal length of an instrument that may hold tissue
    max_refit_change_deg: float = 5.0  # largest turn between the fit to all the tissue and the local one
    first_fit_hops: int = 1  # basin hops of that first fit (hops_only: its pose only starts the local fit)
    # the occluding contour (._contour) in both fits of a view whose instruments touch the tissue, their restarts
    # and the reported covariance; what an edge weighs (2 mm data voxels); the smallest depth step (mm); a fit's
    # steps per search of its pairs (ContourTerm.refresh: 1/3 of the searches, the 36 views' counts kept)
    contour: bool = True
    contour_weight: float = 0.3
    contour_min_step_mm: float = 4.0
    contour_refresh: int = 3


def _pixel_area(pixels: np.ndarray, step_px: float | None) -> float:
    """Image pixels per point: *step_px*², else the pixels' own grid spacing squared."""
    if step_px:
        return float(step_px) ** 2
    if len(pixels) < 4:
        return 1.0
    xs = np.unique(np.round(pixels[:, 0], 3))
    return float(np.median(np.diff(xs))) ** 2 if len(xs) > 1 else 1.0


def tissue_under_tips(
    points: np.ndarray,
    pixels: np.ndarray,
    ends,
    K: np.ndarray,
    *,
    jaw_mm: float = 12.0,
    spacing_mm: float = 2.0,
    ring_px: float = 80.0,
) -> np.ndarray:
    """The tissue the jaws may hold: ``(M, 3)`` camera mm, one tip per instrument first, then distal samples.

    Along the jaws' lines of sight (the last *jaw_mm* of each instrument in
    :func:`ralpmr.stereo.segment.instrument_ends`, every *spacing_mm*) at the median depth of the tissue *points*
    (camera mm, left-image *pixels*) within *ring_px* of the tip (the nearest 20 when fewer).
    """
    pts = np.asarray(points, float).reshape(-1, 3)
    px = np.asarray(pixels, float).reshape(-1, 2)
    if not len(pts) or not len(ends):
        return np.zeros((0, 3))
    Km = np.asarray(K, float)
    K_inv, f = np.linalg.inv(Km), float(Km[0, 0])

    def lift(uv, z):
        rays = np.column_stack([uv, np.ones(len(uv))]) @ K_inv.T
        return rays * (z / rays[:, 2:3])

    tips, distal = [], []
    for tip, part in ends:
        d = np.linalg.norm(px - tip, axis=1)
        ring = d < ring_px
        if ring.sum() < 5:
            ring = d <= np.sort(d)[min(19, len(d) - 1)]
        z = float(np.median(pts[ring, 2]))
        tips.append(lift(np.asarray(tip, float)[None, :], z)[0])
        step_px = spacing_mm * f / z
        bins = np.floor(part[:, 2] / step_px).astype(int)
        for b in range(1, int(jaw_mm / spacing_mm) + 1):
            sel = bins == b
            if sel.any():
                distal.append(lift(part[sel, :2].mean(axis=0)[None, :], z)[0])
    return np.vstack([np.asarray(tips), np.asarray(distal).reshape(-1, 3)])


def deformed_region(points: np.ndarray, contacts: np.ndarray, radius_mm: float) -> np.ndarray:
    """``(N,)`` True for the *points* within *radius_mm* of a contact (none for radius 0 or no contacts)."""
    pts = np.asarray(points, float).reshape(-1, 3)
    c = np.asarray(contacts, float).reshape(-1, 3)
    if not len(pts) or not len(c) or radius_mm <= 0:
        return np.zeros(len(pts), bool)
    d, _ = cKDTree(c).query(pts, k=1)
    return d < radius_mm


def _view_mask(pts, px, image_size, excluded, instrument) -> np.ndarray:
    """Points to fit: finite, outside the excluded pixels, not instrument by geometry."""
    from ..stereo.segment import instrument_points

    w, h = image_size
    keep = np.all(np.isfinite(pts), axis=1)
    if excluded is not None and len(pts):
        ij = np.clip(np.round(px).astype(int), 0, [w - 1, h - 1])
        keep &= ~np.asarray(excluded, bool)[ij[:, 1], ij[:, 0]]
    if instrument is not None and len(pts):
        keep &= ~instrument_points(pts, px, np.asarray(instrument, bool))
    return keep


def _prostate_fraction(result, model_points, model_normals, tissue: np.ndarray, area: float, image_px, memo) -> float:
    """Share of the image where the registered prostate meets the (unmasked) tissue."""
    if model_normals is None or not np.isfinite(result.T_mri_to_camera).all():
        return 0.0
    m = np.asarray(model_points, float)
    res = surface_residuals(
        result.T_mri_to_camera,
        m,
        np.asarray(model_normals, float),
        tissue,
        model_tree=_image_share_index(m, memo),
        below_mm=INLIER_THRESHOLD_MM,
    )
    return float(np.sum(res < INLIER_THRESHOLD_MM) * area / image_px)


def _image_share_index(model_points: np.ndarray, memo: ModelMemo) -> ModelIndex:
    bound = float(np.hypot(INLIER_THRESHOLD_MM, 3.0))  # surface_residuals' search bound at scale 1
    return memo.get(("image_share", bound), (model_points,), lambda: ModelIndex(model_points, reach=bound))


def warm_view(memo: ModelMemo, model_points, model_normals, context_points=None, context_normals=None, options=None):
    """Fill *memo* with what :func:`register_view` and its :func:`~.fuzzy.register_surface` calls derive from the
    models alone."""
    opts = options or RegistrationOptions()
    cp, cn, _ = memo_context(context_points, context_normals, opts, memo)
    m, n = closed_model(model_points, model_normals, opts)
    fit_structures(m, n, cp, cn, opts, memo)
    _image_share_index(np.asarray(model_points, float), memo)


def _visibility_verdict(result: RegistrationResult, prostate_fraction: float, vo: ViewOptions) -> None:
    if prostate_fraction >= vo.min_prostate_fraction:
        return
    if prostate_fraction < vo.not_visible_fraction or result.status == "failed":
        # No plausible fit explains more than a sliver of the image: nothing says the gland is there.
        result.fail(f"prostate not visible (the best fit meets only {100 * prostate_fraction:.1f} % of the image)")
    else:
        limit = 100 * vo.min_prostate_fraction
        result.fail(f"prostate covers only {100 * prostate_fraction:.1f} % of the image (< {limit:g} %)")


def _contour_terms(pts, px, tissue, keep, step_px, K, vo: ViewOptions):
    """The occluding contours (``vo.contour``) of all the tissue and of the fitted tissue, against any tissue behind
    them (``(None, None)`` without)."""
    if not vo.contour:
        return None, None
    edges = depth_edges(pts, px, step_px, tissue, tissue, K, min_step_mm=vo.contour_min_step_mm)
    term = partial(ContourTerm, weight=vo.contour_weight, refresh=vo.contour_refresh)
    return term(edges), term(edges.near(keep))


def _fit_view(model_points, model_normals, pts, px, tissue, keep, contacts, opts, vo, contours, **fixed):
    """Register to the *keep* points; with deformed tissue left out, from a first fit to all the *tissue*.

    The global search needs all the tissue, the local fit and the prediction only what is not deformed; a pose that
    turns by more than ``vo.max_refit_change_deg`` between them fails.  *contours*: the
    :class:`~._contour.ContourTerm` of all the tissue and of the *keep* points (or None), used in the two fits
    only: where the surface alone pins the pose (the clean views: the demo 0.68° / 0.14 mm without, 0.55° /
    0.17 mm with it) it buys no accuracy at the tumour and would cost #13's time.
    """
    fit = partial(register_surface, model_points, model_normals, **fixed)
    if not (tissue & ~keep).any():
        return fit(pts[keep], data_pixels=px[keep], options=opts, contact_points=contacts)
    # Only the first fit's pose is used (it starts the local one): its restarts only hop, and
    # the deformation terms under the instruments (a prediction's, never a pose's) are left out.
    hops = min(vo.first_fit_hops, opts.confidence.basin_hops)
    pose_only = replace(opts, confidence=replace(opts.confidence, basin_hops=hops, hops_only=True))
    first = fit(pts[tissue], data_pixels=px[tissue], options=pose_only, contact_points=None, contour=contours[0])
    if not np.isfinite(first.T_mri_to_camera).all():
        return first
    # local: the finest level only, and no basin hops (a hop would be a global search again)
    finest = replace(opts.schedule, levels=tuple(opts.schedule.levels[-1:]))
    local = replace(opts, schedule=finest, confidence=replace(opts.confidence, basin_hops=0))
    result = fit(
        pts[keep], data_pixels=px[keep], T_init=first.T_mri_to_camera, options=local, contact_points=contacts,
        contour=contours[1],
    )  # fmt: skip
    change = rotation_angle_deg(result.T_mri_to_camera[:3, :3], first.T_mri_to_camera[:3, :3])
    result.extras["deformed_refit"] = {"change_deg": change, "first_status": first.status, "first_reason": first.reason}
    if change > vo.max_refit_change_deg:
        result.fail(
            f"pose turns {change:.1f}° when the tissue near the instruments is left out "
            f"(> {vo.max_refit_change_deg:g}°): it depends on tissue they may have deformed"
        )
    return result


def register_view(
    model_points,
    model_normals,
    points,
    pixels,
    image_size,
    K,
    *,
    excluded=None,
    instrument=None,
    context_points=None,
    context_normals=None,
    target_mri=None,
    step_px: float | None = None,
    reconstruction_flags=None,
    options: RegistrationOptions | None = None,
    view_options: ViewOptions | None = None,
    memo: ModelMemo | None = None,
) -> tuple[RegistrationResult, dict]:
    """Register the pre-op prostate (LPS mm, outward normals) to the tissue a surgical view shows.

    Parameters
    ----------
    points, pixels, image_size, K
        Stereo points (left camera mm), their left-image pixels, ``(w, h)``, the left camera matrix.
    excluded, instrument
        ``(H, W)`` boolean masks: pixels kept out of the fit, and the instruments (None: no masking).
    context_points, context_normals, target_mri, step_px
        The other visible structures (LPS mm) or None; the tumour centroid; the reconstruction grid's spacing (px).
    reconstruction_flags, options, view_options, memo
        As for :func:`~.fuzzy.register_surface`; :class:`ViewOptions`.

    Returns
    -------
    (RegistrationResult, dict)
        The result and the view's figures: ``n_points``, ``n_masked``, ``n_deformed``, ``tissue_fraction``,
        ``prostate_fraction``, ``instrument_contacts``, and per point ``keep`` (fitted) and ``deformed`` (near a
        contact: seen, not fitted).
    """
    from ..stereo.segment import instrument_ends

    vo = view_options or ViewOptions()
    memo = ModelMemo() if memo is None else memo  # shared by the view's fits
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    px = np.asarray(pixels, dtype=float).reshape(-1, 2)
    w, h = image_size
    tissue = _view_mask(pts, px, image_size, excluded, instrument)
    area = _pixel_area(px, step_px)
    tissue_fraction = float(tissue.sum() * area / (w * h))
    info: dict = {"n_points": int(len(pts)), "tissue_fraction": tissue_fraction}
    contacts = np.zeros((0, 3))
    if instrument is not None and tissue.any():
        ends = instrument_ends(np.asarray(instrument, bool))
        ring = vo.contact_ring_px * w / 1280.0
        contacts = tissue_under_tips(pts[tissue], px[tissue], ends, K, jaw_mm=vo.jaw_mm, ring_px=ring)
    deformed = tissue & deformed_region(pts, contacts, vo.deformed_radius_mm)
    keep = tissue & ~deformed
    info.update(n_masked=int((~keep).sum()), n_deformed=int(deformed.sum()), keep=keep, deformed=deformed)
    info["instrument_contacts"] = contacts.round(3).tolist()
    if tissue_fraction < vo.not_visible_fraction:
        info["prostate_fraction"] = 0.0
        why = f"prostate not visible: only {100 * tissue_fraction:.1f} % of the image shows tissue"
        return failed_result(why + " (the rest is instruments, fat or no stereo match)", np.eye(4)), info
    fixed = dict(image_size=image_size, K=K, reconstruction_flags=reconstruction_flags, target_mri=target_mri)
    fixed.update(memo=memo, context_points=context_points, context_normals=context_normals)
    opts = options or RegistrationOptions()
    limits = dict(max_change_deg=vo.context_max_change_deg, max_change_mm=vo.context_max_change_mm)
    opts = replace(opts, context=replace(opts.context, **limits))
    found = contacts if instrument is not None else None
    contours = _contour_terms(pts, px, tissue, keep, float(np.sqrt(area)), K, vo) if deformed.any() else (None, None)
    result = _fit_view(model_points, model_normals, pts, px, tissue, keep, found, opts, vo, contours, **fixed)
    share = _prostate_fraction(result, model_points, model_normals, pts[tissue], area, w * h, memo)
    info["prostate_fraction"] = share
    result.extras["view"] = {k: v for k, v in info.items() if k not in ("keep", "deformed")}
    _visibility_verdict(result, share, vo)
    return result, info
