"""Scene understanding of an endoscope image before registration: what is not tissue to fit.

:func:`segment_scene` labels, in the left image, the pixels whose stereo points must stay out
of the data the prostate is fitted to:

* **instrument** — metal is grey: its chroma (max − min of the smoothed RGB) is far below the
  tissue's, which is red to yellow in every light.  Grey regions large enough to be a shaft
  that reach the image border (instruments enter the view from outside it), plus the small grey
  parts (wrist, jaws) that touch such a region, are instruments; the mask is closed and its
  holes filled.  Then, in 3D (:func:`instrument_points`), points well in front of the tissue
  around them, next to an instrument region, are added: a shaft's edge pixels mix with the
  tissue behind it.
* **specular** — highlights: near-white and brighter than their surroundings.
* **fat** — periprostatic fat is yellow: hue 40–70° with clear saturation (the tissue bed is
  orange-brown, 20–38°; the gland pink-red).
* **blood** — dark, saturated red.
* **smoke** — large low-contrast, low-chroma regions that are not instruments (a haze veil
  over the whole image is not smoke: only regions much flatter than the rest count).

Pure function on the image (uint8 RGB); the thresholds are in :class:`SegmentParams`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

#: Mask names, in the order :attr:`SceneMasks.excluded` combines them.
MASK_NAMES = ("instrument", "specular", "fat", "blood", "smoke")


@dataclass
class SegmentParams:
    """Thresholds of :func:`segment_scene` (chroma and value in [0, 1], hue in degrees).

    Attributes
    ----------
    smooth_px
        Gaussian σ (px at 1280 px width, scaled with the image) before colour measures: sensor
        noise otherwise dominates the chroma of grey metal.
    instrument_max_chroma
        Grey: chroma under this (metal in the phantom: < 0.025; tissue: > 0.05).
    instrument_min_value
        Darker pixels are shadow, not metal.
    instrument_min_area
        Share of the image a border-touching grey region needs to be an instrument.
    attach_px
        Small grey parts within this distance (px at 1280 px) of an instrument join it.
    specular_min_value, specular_max_chroma, specular_over_local
        Near-white, low chroma and this much brighter than the local mean.
    fat_hue_deg, fat_min_chroma
        Fat hue range and minimum chroma.
    blood_max_value, blood_min_chroma
        Dark saturated red (hue < 15° or > 345°).
    smoke_max_contrast, smoke_max_chroma, smoke_min_area
        Smoke: local standard deviation of grey and chroma under these, over a region of at
        least this share of the image.
    dilate_px
        Dilation of the final exclusion (not of the reported masks), px at 1280 px.
    work_width
        Images wider than this are segmented at this width and the masks scaled back
        (the colour measures need no more: 1280 px costs 0.9 s, 640 px 0.25 s).
    """

    smooth_px: float = 2.0
    instrument_max_chroma: float = 0.04
    instrument_min_value: float = 0.12
    instrument_min_area: float = 0.004
    attach_px: float = 6.0
    specular_min_value: float = 0.92
    specular_max_chroma: float = 0.10
    specular_over_local: float = 0.10
    fat_hue_deg: tuple[float, float] = (40.0, 75.0)
    fat_min_chroma: float = 0.14
    blood_max_value: float = 0.45
    blood_min_chroma: float = 0.30
    smoke_max_contrast: float = 0.012
    smoke_max_chroma: float = 0.10
    smoke_min_area: float = 0.02
    dilate_px: float = 3.0
    work_width: int = 640

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class SceneMasks:
    """Boolean (H, W) masks of the left image, one per :data:`MASK_NAMES`."""

    instrument: np.ndarray
    specular: np.ndarray
    fat: np.ndarray
    blood: np.ndarray
    smoke: np.ndarray
    excluded: np.ndarray  # union, dilated: pixels whose points are kept out of the fit
    deformed: np.ndarray | None = None  # tissue seen near the instruments' jaws, not fitted (set after registration)

    def fractions(self) -> dict:
        """Share of the image each mask covers (JSON-ready)."""
        # count_nonzero / size is the mean's exact value, without its float conversion (3.5 → 0.3 ms)
        return {k: np.count_nonzero(m) / m.size for k in (*MASK_NAMES, "excluded") for m in (getattr(self, k),)}


def _px(value: float, width: int) -> float:
    return value * width / 1280.0


def _channel_max_min(img: np.ndarray):
    # Per-pixel max/min over RGB; numpy's axis-2 reductions are ~10x slower on (H, W, 3).
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return np.maximum(np.maximum(r, g), b), np.minimum(np.minimum(r, g), b)


def _colour_measures(rgb: np.ndarray, smooth: float):
    import cv2

    img = rgb.astype(np.float32) / 255.0
    if smooth > 0:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), smooth), np.float32)
    mx, mn = _channel_max_min(img)
    chroma = mx - mn
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)  # float input: H in degrees
    return img, mx, chroma, hsv[..., 0]


def _disk(radius: float):
    import cv2

    r = max(1, int(round(radius)))
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    import cv2

    m = mask.astype(np.uint8)
    h, w = m.shape
    flood = np.pad(m, 1).copy()
    cv2.floodFill(flood, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 1)
    holes = flood[1:-1, 1:-1] == 0
    return mask | holes


def instrument_mask(rgb: np.ndarray, params: SegmentParams | None = None, _measures=None) -> np.ndarray:
    """Instrument pixels of an RGB uint8 image (see the module docstring)."""
    import cv2

    p = params or SegmentParams()
    h, w = rgb.shape[:2]
    _, value, chroma, _ = _measures or _colour_measures(rgb, _px(p.smooth_px, w))
    grey = (chroma < p.instrument_max_chroma) & (value > p.instrument_min_value)
    grey = cv2.morphologyEx(grey.astype(np.uint8), cv2.MORPH_OPEN, _disk(_px(1.5, w))) > 0
    n, lab, stats, _ = cv2.connectedComponentsWithStats(grey.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros((h, w), bool)
    x, y, bw, bh, area = (stats[1:, i] for i in range(5))
    # within a few pixels of the edge: vignetting and lens blur darken the outermost columns
    e = max(2, int(round(0.01 * w)))
    border = (x <= e) | (y <= e) | (x + bw >= w - e) | (y + bh >= h - e)
    big = area >= p.instrument_min_area * h * w
    seed = np.zeros(n, bool)
    seed[1:] = border & big
    inst = seed[lab]
    if seed.any():
        # Wrist and jaws: grey parts next to a shaft (speculars on tissue are not next to one).
        near = cv2.dilate(inst.astype(np.uint8), _disk(_px(p.attach_px, w))) > 0
        touching = np.unique(lab[near & (lab > 0)])
        attach = np.zeros(n, bool)
        attach[touching] = True
        inst = attach[lab]
    inst = cv2.morphologyEx(inst.astype(np.uint8), cv2.MORPH_CLOSE, _disk(_px(3.0, w))) > 0
    return _fill_holes(inst)


def segment_scene(rgb: np.ndarray, params: SegmentParams | None = None) -> SceneMasks:
    """Instrument, specular, fat, blood and smoke masks of a left endoscope image.

    Parameters
    ----------
    rgb
        (H, W, 3) uint8 RGB image.
    params
        :class:`SegmentParams`.

    Returns
    -------
    SceneMasks
        The masks and their dilated union ``excluded``.
    """
    import cv2

    p = params or SegmentParams()
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got shape {rgb.shape}")
    H, W = rgb.shape[:2]
    if p.work_width and p.work_width < W:
        f = p.work_width / W
        small = segment_scene(
            cv2.resize(rgb, (p.work_width, int(round(H * f))), interpolation=cv2.INTER_AREA),
            SegmentParams(**{**p.to_dict(), "work_width": 0}),
        )

        def up(m):
            return cv2.resize(m.astype(np.uint8) * 255, (W, H), interpolation=cv2.INTER_LINEAR) > 127

        return SceneMasks(*(up(getattr(small, k)) for k in (*MASK_NAMES, "excluded")))
    h, w = H, W
    measures = _colour_measures(rgb, _px(p.smooth_px, w))
    img, value, chroma, hue = measures
    inst = instrument_mask(rgb, p, measures)

    raw = rgb.astype(np.float32) / 255.0
    raw_v, raw_min = _channel_max_min(raw)
    raw_c = raw_v - raw_min
    local = cv2.blur(raw_v, (int(_px(31, w)) | 1,) * 2)
    specular = (
        (raw_v > p.specular_min_value) & (raw_c < p.specular_max_chroma) & (raw_v > local + p.specular_over_local)
    )
    specular = cv2.dilate(specular.astype(np.uint8), _disk(_px(2.0, w))) > 0

    fat = (hue >= p.fat_hue_deg[0]) & (hue <= p.fat_hue_deg[1]) & (chroma > p.fat_min_chroma) & ~inst
    fat = cv2.morphologyEx(fat.astype(np.uint8), cv2.MORPH_OPEN, _disk(_px(3.0, w)))
    fat = _fill_holes(cv2.morphologyEx(fat, cv2.MORPH_CLOSE, _disk(_px(4.0, w))) > 0) & ~inst

    blood = (
        ((hue < 15) | (hue > 345))
        & (value < p.blood_max_value)
        & (chroma > p.blood_min_chroma)
        & (chroma > 0.6 * value)
        & ~inst
    )
    blood = cv2.morphologyEx(blood.astype(np.uint8), cv2.MORPH_OPEN, _disk(_px(3.0, w))) > 0

    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    k = (int(_px(15, w)) | 1,) * 2
    mu = cv2.blur(grey, k)
    sd = np.sqrt(np.maximum(cv2.blur(grey * grey, k) - mu * mu, 0.0))
    flat = (sd < p.smoke_max_contrast) & (chroma < p.smoke_max_chroma) & ~inst
    smoke = np.zeros((h, w), bool)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(flat.astype(np.uint8), connectivity=8)
    if n > 1:
        ok = np.zeros(n, bool)
        ok[1:] = stats[1:, 4] >= p.smoke_min_area * h * w
        smoke = ok[lab]

    union = inst | specular | fat | blood | smoke
    excluded = cv2.dilate(union.astype(np.uint8), _disk(_px(p.dilate_px, w))) > 0 if p.dilate_px > 0 else union
    return SceneMasks(inst, specular, fat, blood, smoke, excluded)


def instrument_points(
    points: np.ndarray,
    pixels: np.ndarray,
    instrument: np.ndarray,
    *,
    near_px: float = 24.0,
    min_gap_mm: float = 4.0,
    ring_px: float = 60.0,
) -> np.ndarray:
    """Stereo points that belong to instruments by their geometry.

    A point is an instrument point when its pixel lies within *near_px* of the instrument mask
    and it is at least *min_gap_mm* in front of the tissue around it — the mean depth of the
    points farther from the mask, within about *ring_px* (shafts float well in front of the
    tissue; edge pixels that blend metal and tissue carry the shaft's disparity).

    Parameters
    ----------
    points
        (N, 3) left camera mm.
    pixels
        (N, 2) left-image pixel of each point.
    instrument
        (H, W) boolean instrument mask.

    Returns
    -------
    numpy.ndarray
        (N,) boolean.
    """
    import cv2

    h, w = instrument.shape
    pts = np.asarray(points, float)
    px = np.asarray(pixels, float)
    out = np.zeros(len(pts), bool)
    if not len(pts) or not instrument.any():
        return out
    scale = w / 1280.0
    dist = cv2.distanceTransform((~instrument).astype(np.uint8), cv2.DIST_L2, 3)
    ij = np.clip(np.round(px).astype(int), 0, [w - 1, h - 1])
    d_mask = dist[ij[:, 1], ij[:, 0]]
    inside = d_mask == 0
    out |= inside
    cand = (~inside) & (d_mask < near_px * scale)
    tissue = d_mask > near_px * scale
    if cand.any() and tissue.sum() > 10:
        # The tissue's depth around each candidate: mean tissue z per coarse cell, averaged over
        # the cells within about ring_px (a box filter on the cell grid, empty cells ignored).
        cell = max(4.0, ring_px * scale / 3.0)
        gw, gh = int(np.ceil(w / cell)), int(np.ceil(h / cell))
        gi = np.clip((px[:, 1] / cell).astype(int), 0, gh - 1)
        gj = np.clip((px[:, 0] / cell).astype(int), 0, gw - 1)
        zsum = np.zeros((gh, gw))
        cnt = np.zeros((gh, gw))
        np.add.at(zsum, (gi[tissue], gj[tissue]), pts[tissue, 2])
        np.add.at(cnt, (gi[tissue], gj[tissue]), 1.0)
        k = (7, 7)
        zs = cv2.boxFilter(zsum, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
        cs = cv2.boxFilter(cnt, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
        with np.errstate(invalid="ignore", divide="ignore"):
            z_ref = np.where(cs >= 5, zs / cs, np.nan)
        ci = np.flatnonzero(cand)
        ref = z_ref[gi[ci], gj[ci]]
        out[ci[np.isfinite(ref) & (pts[ci, 2] < ref - min_gap_mm)]] = True
    return out


def _geodesic_from_border(region: np.ndarray) -> np.ndarray | None:
    """Steps from the image border along *region* (−1 outside); None if it does not touch the border."""
    import cv2

    border = np.zeros_like(region)
    for edge in (np.s_[0, :], np.s_[-1, :], np.s_[:, 0], np.s_[:, -1]):
        border[edge] = region[edge]
    if not border.any():
        return None
    # breadth-first by repeated dilation inside the region, on its bounding box (+1 px: the
    # dilation's reach) as uint8 masks: the same steps, without sweeping the rest of the image
    rows, cols = np.flatnonzero(region.any(axis=1)), np.flatnonzero(region.any(axis=0))
    box = np.s_[max(rows[0] - 1, 0) : rows[-1] + 2, max(cols[0] - 1, 0) : cols[-1] + 2]
    inside = region[box].view(np.uint8)
    dist_box = np.full(inside.shape, -1, int)
    front = border[box].view(np.uint8)
    dist_box[front > 0] = 0
    todo = inside.copy()
    todo[front > 0] = 0
    k = np.ones((3, 3), np.uint8)
    d = 0
    while True:
        grown = cv2.dilate(front, k) & todo
        if not grown.any():
            break
        d += 1
        dist_box[grown > 0] = d
        todo ^= grown
        front = grown
    dist = np.full(region.shape, -1, int)
    dist[box] = dist_box
    return dist


def instrument_ends(instrument: np.ndarray, *, min_fraction: float = 0.004) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each instrument's tip and its distal part (the jaws and the wrist that hold the tissue).

    Instruments enter from outside the view, so each instrument region's tip is its pixel
    farthest (geodesically, along the region) from where it meets the image border.  Regions
    under *min_fraction* of the image are ignored, as are regions that do not touch the border.

    Parameters
    ----------
    instrument
        (H, W) boolean instrument mask.

    Returns
    -------
    list of (tip, distal)
        Per instrument region: the tip pixel ``(x, y)``, and ``(M, 3)`` rows ``(x, y, steps)`` of
        the region's pixels (on a grid of at most ~320 px width) with their distance, along the
        region, back from the tip (px of the full image).
    """
    import cv2

    mask = np.asarray(instrument, bool)
    if not mask.any():
        return []
    # at most ~320 px wide: the geodesic distance is a breadth-first sweep over the pixels
    step = max(1, int(np.ceil(mask.shape[1] / 320)))
    small = mask[::step, ::step]
    n_lab, labels = cv2.connectedComponents(small.astype(np.uint8), connectivity=8)
    ends = []
    for lab in range(1, n_lab):
        region = labels == lab
        if region.sum() < min_fraction * small.size:
            continue
        dist = _geodesic_from_border(region)
        if dist is None:
            continue
        i, j = np.unravel_index(int(np.argmax(dist)), dist.shape)
        ii, jj = np.nonzero(region)
        back = (dist[i, j] - dist[ii, jj]) * step
        distal = np.column_stack([jj * step + step / 2.0, ii * step + step / 2.0, back]).astype(float)
        ends.append((np.array([j * step + step / 2.0, i * step + step / 2.0]), distal))
    return ends


def instrument_tips(instrument: np.ndarray, *, min_fraction: float = 0.004) -> np.ndarray:
    """Left-image pixels of the instrument tips (:func:`instrument_ends`): where an instrument may hold tissue.

    Returns
    -------
    numpy.ndarray
        (K, 2) tip pixels ``(x, y)``, one per instrument region (K may be 0).
    """
    ends = instrument_ends(instrument, min_fraction=min_fraction)
    return np.asarray([tip for tip, _ in ends], float).reshape(-1, 2)


def pixels_mask(pixels: np.ndarray, shape: tuple[int, int], radius_px: float) -> np.ndarray:
    """(H, W) boolean mask of the discs of *radius_px* about *pixels* (``(N, 2)`` x, y): points shown as a region."""
    import cv2

    h, w = shape
    mask = np.zeros((h, w), np.uint8)
    ij = np.round(np.asarray(pixels, float).reshape(-1, 2)).astype(int)
    ij = ij[(ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)]
    mask[ij[:, 1], ij[:, 0]] = 1
    r = max(1, int(np.ceil(radius_px)))
    return cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))).astype(bool)


def mask_iou(predicted: np.ndarray, truth: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1 when both are empty)."""
    p, t = np.asarray(predicted, bool), np.asarray(truth, bool)
    union = (p | t).sum()
    return float((p & t).sum() / union) if union else 1.0


__all__ = [
    "MASK_NAMES",
    "SegmentParams",
    "SceneMasks",
    "segment_scene",
    "instrument_ends",
    "instrument_tips",
    "instrument_mask",
    "instrument_points",
    "mask_iou",
    "pixels_mask",
]
