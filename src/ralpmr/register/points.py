"""Point-based registration of paired 3D points (fiducials, landmarks, probed corners; ``docs/landmarks.md``).

The closed-form least-squares rigid or similarity fit (Arun et al. 1987, with Umeyama's 1991 fix against
reflections), the fiducial and target registration errors (Fitzpatrick, West & Maurer 1998) and the detection of
bad picks.  Points are ``(N, 3)`` mm; transforms 4x4 ``T_source_to_target``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputDataError
from ..transforms import apply_transform, make_transform, transform_scale

#: A pair is never an outlier for missing by less than this (mm): what picks on a 3 mm-slice MRI
#: and a stereo endoscope (depth error ~1 mm at 80 mm) achieve.
MIN_OUTLIER_MM = 3.0
#: A pair is an outlier when it misses by more than this many times its expected miss.
OUTLIER_FACTOR = 3.0
#: Minimal triples the least-median-of-squares search tries at most (drawn with seed 0 when there are more).
MAX_TRIALS = 2000
#: Outlier detection needs this many pairs (with fewer a bad one cannot be told apart).
MIN_PAIRS_FOR_OUTLIERS = 5
#: Pairs are "(nearly) collinear" when their second principal extent is under this fraction of
#: the first: the rotation about their line is then set by the localisation noise.
COLLINEAR_RATIO = 0.05
#: Minimal triples flatter than this are skipped by the outlier search.
_DEGENERATE_TRIPLE_RATIO = 1e-3


def _as_points(points, name: str) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputDataError(f"{name} must be an (N, 3) array of points, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        bad = np.flatnonzero(~np.all(np.isfinite(pts), axis=1))
        raise InputDataError(f"{name} has non-finite coordinates (point {int(bad[0])})")
    return pts


def _paired(source, target) -> tuple[np.ndarray, np.ndarray]:
    src, dst = _as_points(source, "source points"), _as_points(target, "target points")
    if src.shape != dst.shape:
        raise InputDataError(f"source has {len(src)} points but target has {len(dst)}")
    return src, dst


def _is_degenerate(points: np.ndarray, ratio: float = COLLINEAR_RATIO) -> bool:
    if len(points) < 3:
        return True
    sv = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return bool(sv[0] <= 0 or sv[1] < ratio * sv[0])


def check_configuration(points: np.ndarray, name: str = "points", *, path=None) -> None:
    """Raise :class:`InputDataError` naming *name* and *path* for fewer than 3 points or points (nearly) on a line."""
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(pts) < 3:
        raise InputDataError(f"{name}: need at least 3 point pairs for a registration, got {len(pts)}", path=path)
    if _is_degenerate(pts):
        raise InputDataError(
            f"{name}: the {len(pts)} points are (nearly) collinear (spread across their line under "
            f"{COLLINEAR_RATIO:.0%} of the spread along it), which leaves the rotation about that line "
            "undetermined; pick points spread in at least two directions",
            path=path,
        )


def fit_transform(source, target, *, similarity: bool = False) -> np.ndarray:
    """``T_source_to_target`` minimising ``Σ ||s R source_i + t − target_i||²`` (s = 1 unless *similarity*)."""
    src, dst = _paired(source, target)
    if len(src) < 3:
        raise InputDataError(f"need at least 3 point pairs for a registration, got {len(src)}")
    w = np.full(len(src), 1.0 / len(src))  # the means below as weighted sums
    mu_s = w @ src
    mu_d = w @ dst
    a = src - mu_s
    b = dst - mu_d
    cov = (b * w[:, None]).T @ a  # Σ w b aᵀ
    U, S, Vt = np.linalg.svd(cov)
    D = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2] = -1.0
    R = U @ np.diag(D) @ Vt
    scale = 1.0
    if similarity:
        var_s = float(w @ np.sum(a * a, axis=1))
        scale = float(S @ D) / var_s
    t = mu_d - scale * R @ mu_s
    return make_transform(R, t, scale)


def residuals(T: np.ndarray, source, target) -> np.ndarray:
    """Per-pair distances ``||T @ source_i − target_i||`` (mm)."""
    return np.linalg.norm(apply_transform(T, np.asarray(source, float)) - np.asarray(target, float), axis=1)


def fle_from_fre(fre_rms: float, n: int) -> float:
    """RMS (3D) FLE from the RMS FRE of a rigid fit of *n* fiducials, ``<FRE²> ≈ (1 − 2/N) <FLE²>``; NaN for n ≤ 2."""
    if n <= 2:
        return float("nan")
    return float(fre_rms) * float(np.sqrt(n / (n - 2.0)))


def expected_tre(fiducials, target, fle_rms: float) -> np.ndarray | float:
    """Expected RMS TRE (mm) at a ``(3,)`` *target* or ``(M, 3)`` targets of ``(N, 3)`` fiducials with RMS FLE.

    ``TRE²(r) ≈ FLE²/N · (1 + 1/3 Σ_k d_k² / f_k²)`` (Fitzpatrick et al. 1998): ``d_k`` the target's distance from
    the k-th principal axis of the fiducials, ``f_k`` the fiducials' RMS distance from it.
    """
    fid = np.asarray(fiducials, dtype=float).reshape(-1, 3)
    n = len(fid)
    check_configuration(fid, "fiducials")
    tgt = np.asarray(target, dtype=float)
    single = tgt.ndim == 1
    tgt = tgt.reshape(-1, 3)
    centroid = fid.mean(axis=0)
    _, _, Vt = np.linalg.svd(fid - centroid, full_matrices=False)
    a = (fid - centroid) @ Vt.T  # fiducials in principal-axis coordinates
    r = (tgt - centroid) @ Vt.T
    ratio = np.zeros(len(tgt))
    for k in range(3):
        others = [j for j in range(3) if j != k]
        f2 = np.mean(np.sum(a[:, others] ** 2, axis=1))
        d2 = np.sum(r[:, others] ** 2, axis=1)
        ratio += d2 / f2
    tre = float(fle_rms) * np.sqrt((1.0 + ratio / 3.0) / n)
    return float(tre[0]) if single else tre


@dataclass
class PointRegistration:
    """Result of :func:`register_points`: *T* fitted to the *inliers*, every pair's residual, FRE, FLE and scale."""

    T: np.ndarray
    residuals_mm: np.ndarray
    inliers: np.ndarray
    fre_rms_mm: float
    fle_mm: float
    scale: float = 1.0
    method: str = "none"
    notes: list[str] = field(default_factory=list)

    @property
    def outliers(self) -> np.ndarray:
        """Indices of the pairs found to be outliers."""
        return np.flatnonzero(~self.inliers)

    @property
    def mean_residual_mm(self) -> float:
        return float(np.mean(self.residuals_mm[self.inliers]))

    @property
    def inlier_fraction(self) -> float:
        return float(np.mean(self.inliers))


def _minimal_subsets(n: int):
    total = n * (n - 1) * (n - 2) // 6
    if total <= MAX_TRIALS:
        yield from itertools.combinations(range(n), 3)
        return
    rng = np.random.default_rng(0)
    for _ in range(MAX_TRIALS):
        yield tuple(rng.choice(n, size=3, replace=False))


def _lmeds_inliers(src, dst, similarity):
    """Least median of squares over minimal triples, then a threshold and refits."""
    n = len(src)
    best_med, best_T = np.inf, None
    for idx in _minimal_subsets(n):
        sub = src[list(idx)]
        if _is_degenerate(sub, _DEGENERATE_TRIPLE_RATIO):
            continue
        T = fit_transform(sub, dst[list(idx)], similarity=similarity)
        med = float(np.median(residuals(T, src, dst)))
        if med < best_med:
            best_med, best_T = med, T
    if best_T is None:
        return np.ones(n, bool)
    r = residuals(best_T, src, dst)
    # Robust FLE from the median residual: for isotropic Gaussian errors a 3D distance
    # has median 1.538 σ and RMS 1.732 σ.
    fle_robust = 1.126 * float(np.median(r))
    inliers = r <= max(MIN_OUTLIER_MM, OUTLIER_FACTOR * fle_robust)
    if inliers.sum() < 3:
        inliers = r <= np.median(r)
    return _confirm_inliers(src, dst, inliers, similarity)


def _prediction_errors(src, dst, inliers, similarity):
    """Each pair's miss when predicted by a fit of the other inliers, and the miss to expect, ``sqrt(FLE² + TRE²)``.

    Predicting a pair rather than fitting it keeps a high-leverage good pair from looking bad and a bad one from hiding.
    """
    n = len(src)
    miss = np.empty(n)
    expected = np.empty(n)
    for i in range(n):
        others = inliers.copy()
        others[i] = False
        if others.sum() < 4 or _is_degenerate(src[others]):
            miss[i], expected[i] = 0.0, np.inf  # too few others to judge pair i by
            continue
        T, fle = _fit_fle(src, dst, others, similarity)
        miss[i] = residuals(T, src[i : i + 1], dst[i : i + 1])[0]
        expected[i] = np.hypot(fle, expected_tre(src[others], src[i], fle))
    return miss, expected


def _confirm_inliers(src, dst, inliers, similarity):
    """Re-decide the pairs by their prediction errors: excluded ones that fit return, misses leave worst first."""
    inliers = inliers.copy()
    for _ in range(2 * len(src)):
        if inliers.sum() < 4 or _is_degenerate(src[inliers]):
            return inliers
        miss, expected = _prediction_errors(src, dst, inliers, similarity)
        ratio = miss / np.maximum(MIN_OUTLIER_MM, OUTLIER_FACTOR * expected)
        back = ~inliers & (ratio <= 1.0)
        if back.any():
            inliers |= back
            continue
        worst = int(np.argmax(np.where(inliers, ratio, -np.inf)))
        if ratio[worst] <= 1.0 or inliers.sum() <= 3:
            return inliers
        inliers[worst] = False
    return inliers


def _fit_fle(src, dst, inliers, similarity) -> tuple[np.ndarray, float]:
    """The fit to the *inliers* and the FLE its residuals imply."""
    T = fit_transform(src[inliers], dst[inliers], similarity=similarity)
    r = residuals(T, src[inliers], dst[inliers])
    return T, fle_from_fre(float(np.sqrt(np.mean(r**2))), int(inliers.sum()))


def _loo_inliers(src, dst, similarity):
    """Drop, one at a time, the pair that a fit of the others predicts worst, while it misses."""
    inliers = np.ones(len(src), bool)
    while inliers.sum() >= MIN_PAIRS_FOR_OUTLIERS:
        idx = np.flatnonzero(inliers)
        miss, expected = _prediction_errors(src[idx], dst[idx], np.ones(len(idx), bool), similarity)
        threshold = np.maximum(MIN_OUTLIER_MM, OUTLIER_FACTOR * expected)
        worst = int(np.argmax(miss / threshold))
        if miss[worst] <= threshold[worst]:
            break
        inliers[idx[worst]] = False
    return inliers


def _select_inliers(src, dst, similarity, outliers: str, notes: list) -> np.ndarray:
    """The pairs :func:`register_points` keeps (boolean mask); what it had to give up goes to *notes*."""
    n = len(src)
    inliers = np.ones(n, bool)
    if outliers == "none":
        return inliers
    if n < MIN_PAIRS_FOR_OUTLIERS:
        notes.append(f"outlier detection needs at least {MIN_PAIRS_FOR_OUTLIERS} pairs; all {n} used")
        return inliers
    if outliers == "ransac":
        lmeds = _lmeds_inliers(src, dst, similarity)
        # LMedS may settle on part of a consistent set that leave-one-out keeps whole, but bad
        # pairs mask each other in leave-one-out: its larger set only when its FLE is within 3x
        loo = _loo_inliers(src, dst, similarity)
        inliers = lmeds
        if loo.sum() > lmeds.sum():
            floor = MIN_OUTLIER_MM / OUTLIER_FACTOR
            fle = [max(floor, _fit_fle(src, dst, m, similarity)[1]) for m in (loo, lmeds)]
            if fle[0] <= 3.0 * fle[1]:
                inliers = loo
    else:
        inliers = _loo_inliers(src, dst, similarity)
    if inliers.sum() < 3 or _is_degenerate(src[inliers]):
        notes.append("outlier detection left too few non-collinear pairs; all pairs used")
        inliers = np.ones(n, bool)
    return inliers


def register_points(
    source,
    target,
    *,
    similarity: bool = False,
    outliers: str = "ransac",
) -> PointRegistration:
    """Register paired points ``(N, 3)`` (e.g. MRI LPS mm and left-camera mm), leaving out pairs with a bad pick.

    A pair is judged by how far a fit of the other inliers misses it, against ``max(MIN_OUTLIER_MM, 3 ·
    sqrt(FLE² + TRE²))``.  *outliers* ``"loo"``: from all pairs, drop the worst predicted while it misses;
    ``"ransac"``: least median of squares over minimal triples (at most ``MAX_TRIALS``, drawn with seed 0), grown and
    pruned by the same test, or the ``"loo"`` set when larger and consistent; ``"none"``: every pair.  Needs 5 pairs
    (else all are used and a note says so).  Raises :class:`InputDataError` for fewer than 3 pairs, mismatched
    lengths, non-finite values or collinear points.
    """
    src, dst = _paired(source, target)
    check_configuration(src, "source points")
    check_configuration(dst, "target points")
    if outliers not in {"ransac", "loo", "none"}:
        raise ValueError(f"outliers must be 'ransac', 'loo' or 'none', not {outliers!r}")
    notes: list[str] = []
    inliers = _select_inliers(src, dst, similarity, outliers, notes)
    T = fit_transform(src[inliers], dst[inliers], similarity=similarity)
    r = residuals(T, src, dst)
    fre = float(np.sqrt(np.mean(r[inliers] ** 2)))
    return PointRegistration(
        T=T,
        residuals_mm=r,
        inliers=inliers,
        fre_rms_mm=fre,
        fle_mm=fle_from_fre(fre, int(inliers.sum())),
        scale=transform_scale(T),
        method=outliers,
        notes=notes,
    )


def spread_mm(points) -> float:
    """RMS distance of points from their centroid."""
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    return float(np.sqrt(np.mean(np.sum((pts - pts.mean(axis=0)) ** 2, axis=1))))


def check_units(
    source, target, source_name: str = "source", target_name: str = "target", *, path=None, max_ratio: float = 5.0
) -> float:
    """``spread(target) / spread(source)``, refused (the likely units named) beyond *max_ratio* either way.

    The same anatomy or board has the same spread in both frames.
    """
    s_src, s_dst = spread_mm(source), spread_mm(target)
    if s_src <= 0 or s_dst <= 0:
        raise InputDataError(f"{source_name if s_src <= 0 else target_name} points all coincide", path=path)
    ratio = s_dst / s_src
    if 1.0 / max_ratio <= ratio <= max_ratio:
        return ratio
    small, big = (target_name, source_name) if ratio < 1 else (source_name, target_name)
    factor = max(ratio, 1.0 / ratio)
    guesses = {
        1000.0: "metres instead of mm",
        10.0: "cm instead of mm",
        100.0: "cm against m",
        25.4: "inches instead of mm",
    }
    guess = min(guesses, key=lambda g: abs(np.log(factor / g)))
    hint = f" — looks like {guesses[guess]}" if abs(np.log(factor / guess)) < np.log(2.0) else ""
    raise InputDataError(
        f"mixed units: the {small} points spread {factor:.0f}x less than the {big} points "
        f"({min(s_src, s_dst):.4g} vs {max(s_src, s_dst):.4g} RMS about their centroid){hint}; "
        "give every coordinate in mm",
        path=path,
    )
