"""Colour-marker tool-tip labelling: the seed paper's HSV detector and its threshold optimisation.

Detector (paper §3.1.1): blur the BGR image with a 3 × 3 Gaussian, convert to
HSV, threshold each tip colour, keep the largest external contour and return
its centroid (x = column, y = row, pixels).

Threshold optimisation (paper §3.1.2): given a handful of images with clicked
ground-truth tip pixels, minimise ``sum_i ||p_gt,i - p_hsv,i||`` over the six
HSV bounds with Nelder–Mead.  A tip that is not detected costs
``miss_penalty_px``, so the search cannot win by finding nothing.

OpenCV's HSV: H in [0, 180), S and V in [0, 255].  A range whose lower hue is
above its upper hue wraps around 0 (red).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputDataError


@dataclass(frozen=True)
class HSVRange:
    """Inclusive HSV bounds; ``lower[0] > upper[0]`` means the hue range wraps through 0."""

    lower: tuple
    upper: tuple

    def as_vector(self) -> np.ndarray:
        return np.array(tuple(self.lower) + tuple(self.upper), dtype=float)

    @classmethod
    def from_vector(cls, v) -> HSVRange:
        v = np.asarray(v, dtype=float)
        h = np.mod(np.round(v[[0, 3]]), 180)
        sv = np.clip(np.round(v[[1, 2, 4, 5]]), 0, 255)
        return cls((int(h[0]), int(sv[0]), int(sv[1])), (int(h[1]), int(sv[2]), int(sv[3])))


#: Starting thresholds for the painted tips (green PSM1, red PSM2).
DEFAULT_RANGES = {
    "green": HSVRange((40, 80, 50), (85, 255, 255)),
    "red": HSVRange((170, 120, 70), (10, 255, 255)),
}


def to_hsv(image_bgr: np.ndarray) -> np.ndarray:
    """3 × 3 Gaussian blur then BGR → HSV (the detector's pre-processing)."""
    import cv2

    img = np.asarray(image_bgr)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise InputDataError(f"expected an 8-bit BGR image (H, W, 3), got {img.dtype} {img.shape}")
    return cv2.cvtColor(cv2.GaussianBlur(img, (3, 3), 0), cv2.COLOR_BGR2HSV)


def hsv_mask(hsv: np.ndarray, rng: HSVRange) -> np.ndarray:
    """Binary mask (uint8 0/255) of the pixels inside *rng*, honouring hue wrap-around."""
    import cv2

    lo, hi = np.array(rng.lower, np.uint8), np.array(rng.upper, np.uint8)
    if rng.lower[0] <= rng.upper[0]:
        return cv2.inRange(hsv, lo, hi)
    a = cv2.inRange(hsv, lo, np.array([179, hi[1], hi[2]], np.uint8))
    b = cv2.inRange(hsv, np.array([0, lo[1], lo[2]], np.uint8), hi)
    return cv2.bitwise_or(a, b)


def largest_blob_centroid(mask: np.ndarray):
    """Centroid ``(x, y)`` of the largest external contour of *mask*, or ``None`` if empty."""
    import cv2

    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    c = max(contours, key=cv2.contourArea)
    m = cv2.moments(c)
    if m["m00"] > 0:
        return float(m["m10"] / m["m00"]), float(m["m01"] / m["m00"])
    pts = c.reshape(-1, 2).astype(float)  # a one-pixel-wide blob has zero area
    return float(pts[:, 0].mean()), float(pts[:, 1].mean())


def detect_tip(image_bgr: np.ndarray, rng: HSVRange, *, hsv: np.ndarray | None = None):
    """Pixel ``(x, y)`` of the tip of colour range *rng* in a BGR image, or ``None``."""
    hsv = to_hsv(image_bgr) if hsv is None else hsv
    return largest_blob_centroid(hsv_mask(hsv, rng))


def detect_tips(image_bgr: np.ndarray, ranges: dict | None = None) -> dict:
    """``{colour: (x, y) or None}`` for every colour range (default: green and red)."""
    ranges = DEFAULT_RANGES if ranges is None else ranges
    hsv = to_hsv(image_bgr)
    return {name: detect_tip(image_bgr, r, hsv=hsv) for name, r in ranges.items()}


def threshold_error(rng: HSVRange, hsv_images, clicks, miss_penalty_px: float = 100.0) -> float:
    """The paper's objective: summed Euclidean distance between detections and clicked points."""
    total = 0.0
    for hsv, gt in zip(hsv_images, clicks):
        p = largest_blob_centroid(hsv_mask(hsv, rng))
        total += miss_penalty_px if p is None else float(np.hypot(p[0] - gt[0], p[1] - gt[1]))
    return total


def optimise_thresholds(
    images,
    clicks,
    initial: HSVRange,
    *,
    max_iter: int = 400,
    miss_penalty_px: float = 100.0,
    step=(8, 40, 40, 8, 40, 40),
    n_starts: int = 3,
):
    """Nelder–Mead search of the HSV bounds that best reproduce clicked tip positions.

    Parameters
    ----------
    images : sequence of BGR uint8 images
    clicks : array_like (N, 2)
        Ground-truth tip pixel ``(x, y)`` per image.
    initial : HSVRange
        Starting thresholds.
    step : 6 numbers
        Size of the initial simplex per bound (H, S, V lower; H, S, V upper);
        the objective is piecewise constant, so the simplex must start wide.
    n_starts : int
        Nelder–Mead runs, started from the best points of a coarse screen of
        the lower saturation and value bounds (the initial point included).

    Returns
    -------
    best : HSVRange
    info : dict
        ``initial_error_px`` and ``final_error_px`` (mean per image), ``n_evaluations``.
    """
    from scipy.optimize import minimize

    clicks = np.asarray(clicks, dtype=float).reshape(-1, 2)
    hsv_images = [to_hsv(im) for im in images]
    if len(hsv_images) != len(clicks) or not hsv_images:
        raise InputDataError(f"{len(hsv_images)} images but {len(clicks)} clicked points")

    def objective(v):
        return threshold_error(HSVRange.from_vector(v), hsv_images, clicks, miss_penalty_px)

    x0 = initial.as_vector()
    # The objective is flat wherever the same blob wins, so a single simplex can stall on a
    # plateau (e.g. a tissue patch that passes the saturation bound).  Screen a coarse grid of
    # the lower saturation / value bounds and start Nelder-Mead from the best few.
    starts: list[tuple[float, int, np.ndarray]] = []
    for s_lo in (x0[1], 64, 128, 192):
        for v_lo in (x0[2], 64, 128, 192):
            v = x0.copy()
            v[1], v[2] = s_lo, v_lo
            starts.append((objective(v), len(starts), v))
    starts.sort(key=lambda t: (t[0], t[1]))
    res, nfev = None, len(starts)
    for _, _, start in starts[:n_starts]:
        simplex = np.vstack([start] + [start + np.eye(6)[i] * step[i] for i in range(6)])
        r = minimize(
            objective,
            start,
            method="Nelder-Mead",
            options={"initial_simplex": simplex, "maxiter": max_iter, "xatol": 0.5, "fatol": 1e-3},
        )
        nfev += r.nfev
        if res is None or r.fun < res.fun:
            res = r
    assert res is not None  # n_starts >= 1
    best = HSVRange.from_vector(res.x)
    n = len(clicks)
    e0, e1 = objective(x0) / n, objective(best.as_vector()) / n
    if e1 > e0:  # rounding can undo a marginal gain; never return worse than the start
        best, e1 = initial, e0
    return best, {"initial_error_px": e0, "final_error_px": e1, "n_evaluations": int(nfev)}
