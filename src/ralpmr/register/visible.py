"""Registration of a surgical view: only the tissue that is seen, every structure that is seen.

:func:`register_view` is what the capture calls between the reconstruction and the scene:

1. the stereo points whose left-image pixels are instruments, fat, speculars, blood or smoke
   (:func:`ralpmr.stereo.segment.segment_scene`), and the points that stand well in front of
   the tissue next to an instrument (:func:`ralpmr.stereo.segment.instrument_points`), are
   kept out of the fit;
2. a view with (almost) no tissue left is ``failed`` — "prostate not visible" — before any fit;
3. the prostate is registered (:func:`ralpmr.register.fuzzy.register_surface`) with the other
   pre-op structures an endoscope sees at the prostate (bladder neck, seminal vesicles,
   urethra, neurovascular bundles) as context, and with the tumour centroid as the target
   of the predicted error;
4. the share of the image where the registered prostate meets the stereo surface is measured:
   under ``min_prostate_fraction`` (10 %) the result is ``failed`` — "prostate covers only …"
   when the fit is otherwise plausible, "prostate not visible" when it is not (then nothing
   says the gland is in the view at all).

The rigid pose stays the reported one.  Pure function on arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .fuzzy import RegistrationOptions, register_surface, surface_residuals
from .result import INLIER_THRESHOLD_MM, RegistrationResult

#: Pre-op structures used as context when their points exist (visible at the prostate in RALP).
VISIBLE_STRUCTURES = ("bladder", "seminal_vesicles", "urethra", "nvb_left", "nvb_right")


@dataclass
class ViewOptions:
    """Settings of :func:`register_view`.

    Attributes
    ----------
    min_prostate_fraction
        The registered prostate must meet the stereo surface over this share of the image.
    not_visible_fraction
        Below this share of tissue (or of prostate), the prostate is "not visible".
    context
        Use the other visible pre-op structures (:data:`VISIBLE_STRUCTURES`).
    context_max_change_deg, context_max_change_mm
        How far the context stage may move the prostate's pose: in a partial view the gland
        alone leaves its roll loose by tens of degrees, which the bladder neck and the
        bundles pin.
    """

    min_prostate_fraction: float = 0.10
    not_visible_fraction: float = 0.02
    context: bool = True
    context_max_change_deg: float = 25.0
    context_max_change_mm: float = 10.0


def _pixel_area(pixels: np.ndarray, step_px: float | None) -> float:
    if step_px:
        return float(step_px) ** 2
    if len(pixels) < 4:
        return 1.0
    # the reconstruction's grid spacing, from the pixels themselves
    xs = np.unique(np.round(pixels[:, 0], 3))
    return float(np.median(np.diff(xs))) ** 2 if len(xs) > 1 else 1.0


def tissue_under_tips(points: np.ndarray, pixels: np.ndarray, tips_px: np.ndarray) -> np.ndarray:
    """The tissue an instrument tip may press on: per tip, the kept point whose pixel is nearest.

    Parameters
    ----------
    points, pixels
        The tissue's stereo points (camera mm) and their left-image pixels.
    tips_px
        ``(K, 2)`` tip pixels (:func:`ralpmr.stereo.segment.instrument_tips`).

    Returns
    -------
    numpy.ndarray
        ``(K, 3)`` camera mm (``(0, 3)`` without tips or points).
    """
    pts = np.asarray(points, float).reshape(-1, 3)
    tips = np.asarray(tips_px, float).reshape(-1, 2)
    if not len(pts) or not len(tips):
        return np.zeros((0, 3))
    px = np.asarray(pixels, float).reshape(-1, 2)
    nearest = np.argmin(np.linalg.norm(px[None, :, :] - tips[:, None, :], axis=2), axis=1)
    return pts[nearest]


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
) -> tuple[RegistrationResult, dict]:
    """Register the pre-op prostate to the tissue a surgical view shows.

    Parameters
    ----------
    model_points, model_normals
        Pre-op prostate surface points and outward normals (LPS mm).
    points, pixels
        Stereo points (left camera mm) and their left-image pixels.
    image_size, K
        ``(w, h)`` and the left camera matrix.
    excluded, instrument
        (H, W) boolean masks of the left image: pixels kept out of the fit, and the
        instrument pixels (for the geometric instrument test).  None: no masking.
    context_points, context_normals
        The other visible structures' points and normals (LPS mm), or None.
    target_mri
        Tumour centroid (LPS mm) for ``predicted_tre_mm``.
    step_px
        The reconstruction grid's spacing (px): each point stands for ``step_px²`` pixels.
    reconstruction_flags, options
        As for :func:`ralpmr.register.fuzzy.register_surface`.
    view_options
        :class:`ViewOptions`.

    Returns
    -------
    (RegistrationResult, dict)
        The result, and the view figures: ``n_points``, ``n_masked``, ``tissue_fraction``,
        ``prostate_fraction`` (shares of the image), ``keep`` (boolean per input point).
    """
    from ..stereo.segment import instrument_points, instrument_tips

    vo = view_options or ViewOptions()
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    px = np.asarray(pixels, dtype=float).reshape(-1, 2)
    w, h = image_size
    keep = np.all(np.isfinite(pts), axis=1)
    if excluded is not None and len(pts):
        ij = np.clip(np.round(px).astype(int), 0, [w - 1, h - 1])
        keep &= ~np.asarray(excluded, bool)[ij[:, 1], ij[:, 0]]
    if instrument is not None and len(pts):
        keep &= ~instrument_points(pts, px, np.asarray(instrument, bool))
    area = _pixel_area(px, step_px)
    tissue_fraction = float(keep.sum() * area / (w * h))
    info = {"n_points": int(len(pts)), "n_masked": int((~keep).sum()), "tissue_fraction": tissue_fraction, "keep": keep}
    opts = options or RegistrationOptions()
    if vo.context:
        opts = replace(
            opts,
            context=replace(
                opts.context, max_change_deg=vo.context_max_change_deg, max_change_mm=vo.context_max_change_mm
            ),
        )
    if tissue_fraction < vo.not_visible_fraction:
        result = RegistrationResult(
            status="failed",
            T_mri_to_camera=np.eye(4),
            confidence=0.0,
            reason=f"prostate not visible: only {100 * tissue_fraction:.1f} % of the image "
            "shows tissue (the rest is instruments, fat or no stereo match)",
        )
        info["prostate_fraction"] = 0.0
        return result, info
    contacts = None
    if instrument is not None and keep.any():
        contacts = tissue_under_tips(pts[keep], px[keep], instrument_tips(np.asarray(instrument, bool)))
    result = register_surface(
        model_points,
        model_normals,
        pts[keep],
        data_pixels=px[keep],
        image_size=image_size,
        K=K,
        options=opts,
        reconstruction_flags=reconstruction_flags,
        context_points=context_points if vo.context else None,
        context_normals=context_normals if vo.context else None,
        target_mri=target_mri,
        contact_points=contacts,
    )
    m = np.asarray(model_points, float)
    n = np.asarray(model_normals, float) if model_normals is not None else None
    if n is not None and np.isfinite(result.T_mri_to_camera).all():
        res = surface_residuals(result.T_mri_to_camera, m, n, pts[keep])
        prostate_fraction = float(np.sum(res < INLIER_THRESHOLD_MM) * area / (w * h))
    else:
        prostate_fraction = 0.0
    info["prostate_fraction"] = prostate_fraction
    info["instrument_contacts"] = 0 if contacts is None else int(len(contacts))
    result.extras["view"] = {k: v for k, v in info.items() if k != "keep"}
    if prostate_fraction < vo.min_prostate_fraction:
        if prostate_fraction < vo.not_visible_fraction or result.status == "failed":
            # No plausible fit explains more than a sliver of the image: nothing says the gland is there.
            why = f"prostate not visible (the best fit meets only {100 * prostate_fraction:.1f} % of the image)"
        else:
            why = (
                f"prostate covers only {100 * prostate_fraction:.1f} % of the image "
                f"(< {100 * vo.min_prostate_fraction:g} %)"
            )
        result.reason = why + ("; " + result.reason if result.reason else "")
        result.status = "failed"
    return result, info


__all__ = ["VISIBLE_STRUCTURES", "ViewOptions", "register_view", "tissue_under_tips"]
