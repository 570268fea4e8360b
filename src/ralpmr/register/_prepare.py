"""Inputs of the surface registration, cleaned and checked: the :class:`Problem` the stages share."""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from ..log import get_logger
from ..transforms import R_LPS_TO_CAMERA_PRIOR
from ._cloud import estimate_normals, robust_extent, voxel_downsample
from ._objective import Footprint
from .options import RegistrationOptions
from .prior import select_central_region
from .result import RegistrationResult, failed_result

log = get_logger("register")


@dataclass
class Problem:
    """The cleaned registration problem (see :func:`prepare`)."""

    m: np.ndarray  # model points and outward unit normals (LPS mm), finite, at most 1 mm dense
    n: np.ndarray
    d: np.ndarray  # data points (camera mm) of the central region
    d_wide: np.ndarray  # all the front data
    cp: np.ndarray | None  # context structures' points and normals, or None
    cn: np.ndarray | None
    footprint: Footprint
    n_nan: int  # data rows dropped as non-finite
    rng: np.random.Generator  # of the subsampling (its draws are in a fixed order)


class ModelMemo:
    """The pre-op-only work of the registrations of one pre-op, done once, kept with it (``Preop.registration_memo``).

    An entry is used only while its inputs equal the arrays it was built from, so a wrong memo costs time, never
    correctness.  Thread-safe; the values are read-only.
    """

    def __init__(self) -> None:
        self._entries: dict = {}
        self._lock = threading.Lock()

    def __reduce__(self):
        return ModelMemo, ()  # a pickled or copied pre-op starts with an empty memo (no lock to copy)

    def get(self, key: tuple, inputs: tuple, build):
        """``build()`` for *key*, computed once while *inputs* (arrays or None) stay the same."""
        with self._lock:
            hit = self._entries.get(key)
        if hit is not None and len(hit[0]) == len(inputs) and all(map(_same_array, hit[0], inputs)):
            return hit[1]
        value = build()
        kept = tuple(None if a is None else np.array(a) for a in inputs)
        with self._lock:
            self._entries[key] = (kept, value)
        return value


def _same_array(kept, given) -> bool:
    if kept is None or given is None:
        return kept is None and given is None
    return kept.shape == np.shape(given) and bool(np.array_equal(kept, given))


def read_only(*arrays):
    """The arrays, flagged read-only (a memo's values are shared by every registration)."""
    for a in arrays:
        if a is not None:
            a.flags.writeable = False
    return arrays


def _clean_data(data_points, data_pixels):
    """Finite data points in front of the camera (and their pixels), and the count of non-finite rows."""
    d_all = np.asarray(data_points, dtype=float).reshape(-1, 3)
    finite = np.all(np.isfinite(d_all), axis=1)
    n_nan = int((~finite).sum())
    pix = None if data_pixels is None else np.asarray(data_pixels, dtype=float).reshape(-1, 2)
    if pix is not None and len(pix) != len(d_all):
        raise ValueError(f"data_pixels has {len(pix)} rows for {len(d_all)} data points")
    keep = finite & (d_all[:, 2] > 0)  # in front of the camera
    if pix is not None:
        keep &= np.all(np.isfinite(pix), axis=1)
    return d_all[keep], (None if pix is None else pix[keep]), n_nan


def _clean_model(model_points, model_normals, d: np.ndarray, T_init):
    """Finite model points with unit outward normals (estimated when None, flipped when inward)."""
    m = np.asarray(model_points, dtype=float).reshape(-1, 3)
    if model_normals is None:
        m = m[np.all(np.isfinite(m), axis=1)]
        n = estimate_normals(m)
    else:
        n = np.asarray(model_normals, dtype=float).reshape(-1, 3)
        if len(n) != len(m):
            raise ValueError(f"model_normals has {len(n)} rows for {len(m)} model points")
        mfin = np.all(np.isfinite(m), axis=1) & np.all(np.isfinite(n), axis=1)
        m, n = m[mfin], n[mfin]
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    if len(m) < 50:
        return m, n
    if np.linalg.norm(n.mean(axis=0)) > 0.5:
        # An open patch (normals of a closed surface cancel out): its outward side is
        # the one the camera sees at the start pose.
        R0 = R_LPS_TO_CAMERA_PRIOR if T_init is None else np.asarray(T_init, dtype=float)[:3, :3]
        y0 = m @ R0.T + (0.0 if T_init is None else np.asarray(T_init, dtype=float)[:3, 3])
        if T_init is None:
            y0 = y0 - y0.mean(axis=0) + np.median(d, axis=0)
        if np.mean(np.einsum("ij,ij->i", n @ R0.T, -y0)) < 0:
            log.info("open model surface with normals facing away from the camera; flipping them")
            n = -n
    elif np.mean(np.einsum("ij,ij->i", n, m - m.mean(axis=0))) < 0:
        log.info("model normals point inwards; flipping them")
        n = -n
    return m, n


def _clean_context(context_points, context_normals, cap: int, rng):
    """Finite context points with unit normals (estimated when None), at most *cap* of them."""
    if context_points is None or not len(context_points):
        return None, None
    cp = np.asarray(context_points, dtype=float).reshape(-1, 3)
    cn = estimate_normals(cp) if context_normals is None else np.asarray(context_normals, dtype=float).reshape(-1, 3)
    ok = np.all(np.isfinite(cp), axis=1) & np.all(np.isfinite(cn), axis=1)
    cp, cn = cp[ok], cn[ok] / np.maximum(np.linalg.norm(cn[ok], axis=1, keepdims=True), 1e-12)
    if len(cp) > cap:
        keep = rng.choice(len(cp), cap, replace=False)
        cp, cn = cp[keep], cn[keep]
    return cp, cn


def _capped_model(m: np.ndarray, n: np.ndarray, opts: RegistrationOptions):
    if len(m) > opts.schedule.max_model_points * 4:
        # Dense pre-op samples carry no more information than a 1 mm grid.
        m, n = voxel_downsample(m, 1.0, n)
    return m, n


def closed_model(model_points, model_normals, opts: RegistrationOptions):
    """The model as :func:`prepare` cleans it, without the data (exact for a closed surface)."""
    m, n = _clean_model(model_points, model_normals, np.zeros((1, 3)), None)
    return _capped_model(m, n, opts)


def memo_context(context_points, context_normals, opts: RegistrationOptions, memo: ModelMemo):
    """:func:`_clean_context` and the generator after its draws (from *memo* when it holds them)."""

    def build():
        rng = np.random.default_rng(opts.seed)
        cp, cn = _clean_context(context_points, context_normals, opts.schedule.max_model_points * 8, rng)
        return read_only(cp, cn), rng.bit_generator.state

    key = ("context", opts.seed, opts.schedule.max_model_points)
    (cp, cn), state = memo.get(key, (context_points, context_normals), build)
    rng = np.random.default_rng()
    rng.bit_generator.state = state
    return cp, cn, rng


def prepare(
    model_points,
    model_normals,
    data_points,
    T_init,
    view,
    context,
    opts: RegistrationOptions,
    memo: ModelMemo,
) -> Problem | RegistrationResult:
    """Clean and check the inputs: a :class:`Problem`, or a failed result (too few points, units).

    *view* is ``(data_pixels, image_size, K)``, *context* ``(context_points, context_normals)``, any of them None;
    the rest as for :func:`~.fuzzy.register_surface`.
    """
    data_pixels, image_size, K = view
    context_points, context_normals = context
    T_fallback = np.eye(4) if T_init is None else np.asarray(T_init, dtype=float)
    d, pix, n_nan = _clean_data(data_points, data_pixels)
    m, n = _clean_model(model_points, model_normals, d, T_init)
    if len(m) < 50:
        return failed_result(f"model has only {len(m)} finite points", T_fallback, n_dropped_nan=n_nan)
    region = select_central_region(d, pixels=pix, image_size=image_size, K=K, fraction=opts.central_fraction)
    d_wide, d = d, d[region]
    common = dict(n_data_used=len(d), n_dropped_nan=n_nan)
    acc = opts.acceptance
    if len(d) < acc.min_data_points:
        why = f"too few data points in the region: {len(d)} < {acc.min_data_points}"
        return failed_result(why, T_fallback, **common)
    ext_m, ext_d = robust_extent(m), robust_extent(d)
    ratio = ext_m / max(ext_d, 1e-12)
    if ratio > acc.max_extent_ratio or ratio < 1.0 / acc.max_extent_ratio:
        hint = " (data looks like metres, model like mm?)" if ratio > 1 else " (model looks like metres, data like mm?)"
        why = f"model and data scales differ: model extent {ext_m:.3g}, data extent {ext_d:.3g} (ratio {ratio:.3g})"
        return failed_result(why + hint, T_fallback, **common)
    m, n = _capped_model(m, n, opts)
    footprint = Footprint(d, opts.objective.footprint_cell_mm)
    cp, cn, rng = memo_context(context_points, context_normals, opts, memo)
    return Problem(m, n, d, d_wide, cp, cn, footprint, n_nan, rng)
