"""Stereo surface reconstruction: rectify → SGBM → grid reprojection → clean-up → mesh.

:func:`reconstruct_stereo` follows the RALP paper's pipeline:

1. **quality** — blank / saturated / smeared checks (:mod:`ralpmr.stereo.quality`);
   disparities seen through a smeared region (either lens) are discarded.
2. **rectify** — the pair is shrunk to the working scale (default ½) and rectified.
3. **disparity** — SGBM.  A quick SGBM pass at ¼ of the working scale over the full
   configured range (paper: [-160, 160] px) finds the disparities actually present;
   the working pass then searches only that span plus a margin.  This is faster and
   has fewer chances to lock onto a wrong match than searching 320 disparities.
4. **reproject** — every ``step``-th pixel of the *unrectified* left image (paper: 5)
   is mapped into the rectified image, its disparity interpolated there,
   triangulated with ``Q`` and rotated back by ``R1ᵀ``, so points are in the left
   unrectified camera frame (mm) and ``pixels`` are exact left-image positions.
5. **cleanup** — depth threshold, grid support test, DBSCAN (:mod:`ralpmr.stereo.cleanup`).
6. **mesh** — Delaunay triangulation of the kept pixels, long/thin triangles dropped.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from ..errors import InputDataError
from ..io.calibration import StereoCalibration
from ..io.images import check_image_size
from ..log import get_logger
from .cleanup import CleanupParams, dbscan_mask, depth_mask, grid_support_mask, lattice_radius, median_spacing_mm
from .disparity import SGBMParams, compute_disparity
from .mesh import MeshParams, image_uv, triangulate_image_points
from .quality import QualityParams, assess_pair
from .rectify import compute_rectification, rectify_pair, sample_grid

log = get_logger("stereo.reconstruct")

STEPS = ("quality", "rectify", "disparity", "reproject", "cleanup", "mesh")


@dataclass
class ReconstructionParams:
    """All settings of :func:`reconstruct_stereo`.

    Attributes
    ----------
    sgbm, cleanup, mesh, quality : per-step settings
    step : reconstruct every ``step``-th pixel of the left image (paper: 5)
    max_points : when every ``step``-th pixel would give more matched points than this,
        the grid is coarsened just enough (the paper reports 10,000–20,000 points per
        pair; ``None`` keeps ``step``)
    adaptive_range : narrow the SGBM search to the disparities a coarse pass finds
    coarse_factor : scale of the coarse pass relative to ``sgbm.scale``
    range_margin_px : margin (full-resolution px) added on both sides of the coarse span
    min_valid_fraction : below this fraction of grid pixels kept → ``"low_valid_fraction"``
    min_working_width : SGBM runs on images at least this wide (px): a small endoscope frame
        (720 × 576 PAL) at the default ½ scale loses sub-pixel precision that costs 0.2 mm at
        the p95 of the open-CAS liver; 0 keeps ``sgbm.scale`` as it is
    """

    sgbm: SGBMParams = field(default_factory=SGBMParams)
    cleanup: CleanupParams = field(default_factory=CleanupParams)
    mesh: MeshParams = field(default_factory=MeshParams)
    quality: QualityParams = field(default_factory=QualityParams)
    step: int = 5
    max_points: int | None = 40_000
    adaptive_range: bool = True
    coarse_factor: float = 0.25
    range_margin_px: float = 16.0
    min_valid_fraction: float = 0.3
    min_working_width: int = 540

    def __post_init__(self):
        if self.step < 1:
            raise ValueError(f"step must be >= 1, got {self.step}")
        if self.max_points is not None and self.max_points < 1:  # a negative one made the grid step NaN
            raise ValueError(f"max_points must be >= 1 or None (no limit), got {self.max_points}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Reconstruction:
    """A reconstructed surface patch in the left (unrectified) camera frame, mm.

    Attributes
    ----------
    points : (N, 3) float64, left camera frame, mm
    colors : (N, 3) uint8 RGB from the left image
    pixels : (N, 2) float, (x, y) of each point in the left unrectified image
    faces : (M, 3) int32 triangles over ``points``
    uv : (N, 2) texture coordinates into the left image (glTF: origin top-left)
    valid_fraction : kept points / grid pixels considered
    warnings : e.g. ``"low_valid_fraction"``, ``"image_blank"``, ``"image_saturated"``, ``"image_smeared"``
    counts : point counts after each step, clusters, triangles
    timings_s : seconds per step (and ``"total"``)
    quality : per-image quality figures
    disparity_range_px : searched (min, max) disparity, full-resolution px
    image_size : (w, h) of the left image
    """

    points: np.ndarray
    colors: np.ndarray
    pixels: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    valid_fraction: float
    warnings: list[str]
    counts: dict
    timings_s: dict
    quality: dict = field(default_factory=dict)
    disparity_range_px: tuple[float, float] | None = None
    image_size: tuple[int, int] | None = None

    def summary(self) -> dict:
        """JSON-ready description (what ``reconstruction.json`` holds)."""
        return {
            "frame": "left camera, unrectified (OpenCV: x right, y down, z forward), mm",
            "image_size": list(self.image_size) if self.image_size else None,
            "n_points": int(len(self.points)),
            "n_faces": int(len(self.faces)),
            "valid_fraction": float(self.valid_fraction),
            "warnings": list(self.warnings),
            "counts": self.counts,
            "timings_s": self.timings_s,
            "quality": self.quality,
            "disparity_range_px": None
            if self.disparity_range_px is None
            else [float(v) for v in self.disparity_range_px],
        }


def _adaptive_range(left_r, right_r, params: ReconstructionParams, scale: float) -> tuple[int, int] | None:
    """(min, num) working-px disparity range from a coarse SGBM pass, or None if it found too little."""
    import math

    import cv2

    f = params.coarse_factor
    small = [cv2.resize(im, None, fx=f, fy=f, interpolation=cv2.INTER_AREA) for im in (left_r, right_r)]
    coarse_params = SGBMParams(
        **{**params.sgbm.to_dict(), "scale": max(0.05, scale * f), "mode": "sgbm_3way", "block_size": 3}
    )
    d = compute_disparity(small[0], small[1], coarse_params)
    valid = d[np.isfinite(d) & (d > 0)]
    if valid.size < 0.05 * d.size:
        return None
    lo_c, hi_c = np.percentile(valid, [0.5, 99.5])
    margin = params.range_margin_px * scale + 2.0 / f  # coarse pixels are 1/f working px wide
    full_lo, full_num = params.sgbm.working_range(scale)
    lo = max(full_lo, math.floor(lo_c / f - margin))
    hi = min(full_lo + full_num, math.ceil(hi_c / f + margin))
    num = max(16, int(math.ceil((hi - lo) / 16.0)) * 16)
    return lo, num


def _drop_smeared(disp: np.ndarray, smear: dict, rect) -> np.ndarray:
    """Invalidate disparities seen through a smear: the left pixel, or its match in the right image, is smeared."""
    import cv2

    disp = disp.copy()
    h, w = disp.shape
    for side, maps in (("left", rect.maps_left), ("right", rect.maps_right)):
        m = smear[side]
        if m is None:
            continue
        m = cv2.resize(m.astype(np.uint8), rect.size, interpolation=cv2.INTER_NEAREST)
        m_r = cv2.remap(m, maps[0], maps[1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0
        if side == "left":
            disp[m_r] = np.nan
        else:
            ys, xs = np.nonzero(np.isfinite(disp))
            xr = np.clip(np.round(xs - disp[ys, xs]).astype(int), 0, w - 1)
            hit = m_r[ys, xr]
            disp[ys[hit], xs[hit]] = np.nan
    return disp


@dataclass
class _GridSample:
    """Every ``step``-th left-image pixel with its rectified position and interpolated disparity."""

    step: int
    pixels: np.ndarray  # (N, 2) left unrectified image positions
    rectified: np.ndarray  # (N, 2) the same pixels in the rectified image
    inside: np.ndarray  # (N,) bool, inside the caller's mask
    cols: int  # grid columns (rows of ``pixels`` reshape to (-1, cols))
    disparity: np.ndarray  # (N,) working-px disparity, NaN where none
    good: np.ndarray  # (N,) bool, inside and matched


def _check_mask(mask: np.ndarray | None, left_rgb: np.ndarray) -> np.ndarray | None:
    """The caller's mask as a 2-D array at the image size (InputDataError naming both sizes if not)."""
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape[:2] != left_rgb.shape[:2]:
        raise InputDataError(
            f"mask is {m.shape[1]}x{m.shape[0]} but the images are {left_rgb.shape[1]}x{left_rgb.shape[0]}",
            path="mask",
        )
    return m if m.ndim == 2 else m[..., 0]


def _rectify_stage(left_rgb, right_rgb, calib: StereoCalibration, params: ReconstructionParams):
    """Working-scale SGBM settings, the rectification and the rectified pair."""
    sg = params.sgbm
    width = calib.image_size[0]
    if params.min_working_width and width * sg.scale < params.min_working_width:
        sg = SGBMParams(**{**sg.to_dict(), "scale": min(1.0, params.min_working_width / width)})
    rect = compute_rectification(calib, sg.scale)
    left_r, right_r = rectify_pair(left_rgb, right_rgb, rect)
    return sg, rect, left_r, right_r


def _disparity_stage(left_r, right_r, sg: SGBMParams, rect, params: ReconstructionParams, smear: dict):
    """SGBM over the (adaptive) range, smeared matches dropped: (disparity, range min, range size) in working px."""
    rng = _adaptive_range(left_r, right_r, params, rect.scale) if params.adaptive_range else None
    lo, num = rng if rng is not None else sg.working_range(rect.scale)
    disp = compute_disparity(left_r, right_r, sg, lo, num)
    if smear["left"] is not None or smear["right"] is not None:
        disp = _drop_smeared(disp, smear, rect)
    return disp, lo, num


def _sample_disparity(disp: np.ndarray, calib: StereoCalibration, rect, step: int, mask) -> _GridSample:
    """The disparity at every ``step``-th left-image pixel, looked up in the rectified image."""
    import cv2

    pixels, rectified = sample_grid(calib, rect, step)
    if mask is None:
        inside = np.ones(len(pixels), bool)
    else:
        inside = mask[pixels[:, 1].astype(int), pixels[:, 0].astype(int)] > 0
    cols = len(np.arange(step // 2, calib.image_size[0], step))
    d = cv2.remap(
        disp,
        rectified[:, 0].reshape(-1, cols),
        rectified[:, 1].reshape(-1, cols),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=float("nan"),
    ).ravel()
    good = inside & np.isfinite(d) & (d > 0)
    return _GridSample(step, pixels, rectified, inside, cols, d, good)


def _choose_grid(disp, calib: StereoCalibration, rect, params: ReconstructionParams, mask) -> _GridSample:
    """The grid at ``params.step``, coarsened just enough to match at most ``params.max_points``."""
    grid = _sample_disparity(disp, calib, rect, params.step, mask)
    if params.max_points and grid.good.sum() > params.max_points:
        # Matched points bound the kept ones: coarsen the grid just enough.
        step = int(np.ceil(params.step * np.sqrt(grid.good.sum() / params.max_points)))
        while True:
            grid = _sample_disparity(disp, calib, rect, step, mask)
            if grid.good.sum() <= params.max_points:
                break
            step += 1
    return grid


def _reproject_stage(grid: _GridSample, rect) -> np.ndarray:
    """(N, 3) points in the left unrectified camera frame (mm), NaN where the grid has no match."""
    # Column by column: (N, 4) @ (4, 4) products take 1.5-16 ms here (BLAS threads on a loaded machine), this ~1 ms.
    x, y, d = grid.rectified[:, 0].astype(float), grid.rectified[:, 1].astype(float), grid.disparity
    Q, R1 = rect.Q, rect.R1
    hom = [Q[k, 0] * x + Q[k, 1] * y + Q[k, 2] * d + Q[k, 3] for k in range(4)]
    points_all = np.empty((len(d), 3))
    with np.errstate(divide="ignore", invalid="ignore"):  # unmatched grid points (d ≤ 0) are NaN'd below
        rectified = [hom[k] / hom[3] for k in range(3)]
        for k in range(3):  # R1ᵀ · x: rectified → unrectified left frame
            points_all[:, k] = rectified[0] * R1[0, k] + rectified[1] * R1[1, k] + rectified[2] * R1[2, k]
    points_all[~grid.good] = np.nan
    return points_all


def _cleanup_stage(points_all: np.ndarray, grid: _GridSample, rect, cp: CleanupParams, counts: dict) -> np.ndarray:
    """Indices of the grid points kept by the depth threshold, grid support and DBSCAN; *counts* gets each."""
    keep = grid.good & depth_mask(points_all, cp.min_depth_mm, cp.max_depth_mm)
    counts["depth_threshold"] = int(keep.sum())
    zgrid = np.where(keep, points_all[:, 2], np.nan).reshape(-1, grid.cols)
    if cp.support_mm is not None:
        keep &= grid_support_mask(zgrid, cp.support_mm, cp.support_rel, cp.min_support).ravel()
    counts["support_filter"] = int(keep.sum())
    idx = np.flatnonzero(keep)
    full_f = rect.focal_px / rect.scale
    eps = cp.dbscan_eps_mm
    if eps is None:
        eps = cp.dbscan_eps_factor * median_spacing_mm(zgrid, grid.step, full_f)
    clusters = {"clusters": 0, "kept_clusters": 0, "noise": 0}
    if len(idx):
        radius = lattice_radius(eps, grid.step, full_f, float(points_all[idx, 2].min()))
        m_db, clusters = dbscan_mask(
            points_all[idx],
            eps,
            cp.dbscan_min_samples,
            cp.min_cluster_fraction,
            cp.dbscan_backend,
            grid=(idx, zgrid.shape, radius),
        )
        idx = idx[m_db]
    counts["dbscan"] = int(len(idx))
    counts.update({f"dbscan_{k}": v for k, v in clusters.items()})
    return idx


def mesh_surface(rec: Reconstruction, params: ReconstructionParams | None = None) -> Reconstruction:
    """The reconstruction with its mesh (step 6): a new record; *rec* is not changed.

    ``reconstruct_stereo(..., mesh=False)`` then this gives the record that
    ``reconstruct_stereo(...)`` gives: the capture registers the points while the mesh is
    made (only the scene needs it).
    """
    params = params or ReconstructionParams()
    t = time.perf_counter()
    faces, mesh_info = triangulate_image_points(rec.pixels, rec.points, params.mesh, grid_step=rec.counts["step_px"])
    counts = {**rec.counts, "faces": int(len(faces))}
    counts.update({f"mesh_{k}": v for k, v in mesh_info.items() if k != "max_edge_mm"})
    seconds = time.perf_counter() - t
    timings = {k: v for k, v in rec.timings_s.items() if k != "total"}
    timings.update(mesh=round(seconds, 4), total=round(rec.timings_s.get("total", 0.0) + seconds, 4))
    return replace(rec, faces=faces, counts=counts, timings_s=timings)


def reconstruct_stereo(
    left_rgb: np.ndarray,
    right_rgb: np.ndarray,
    calib: StereoCalibration,
    params: ReconstructionParams | None = None,
    *,
    mask: np.ndarray | None = None,
    mesh: bool = True,
) -> Reconstruction:
    """Reconstruct the surface seen by a calibrated stereo pair.

    Parameters
    ----------
    left_rgb, right_rgb : (H, W, 3) uint8 RGB images at the calibration's size
    calib : the stereo calibration (mm)
    params : settings (defaults: the paper's range [-160, 160], every 5th pixel)
    mask : optional (H, W) left-image mask; only pixels where it is non-zero are reconstructed
    mesh : False leaves the faces empty (and their counts out): :func:`mesh_surface` adds them

    Returns
    -------
    Reconstruction — points in the left unrectified camera frame (mm), colours,
    left-image pixels, mesh faces and UVs, valid fraction, warnings, counts and
    per-step timings.  Bad images (blank, saturated, smeared) do not raise: the
    result carries the warning and a low valid fraction.
    """
    params = params or ReconstructionParams()
    check_image_size(left_rgb, calib, "left image")
    check_image_size(right_rgb, calib, "right image")
    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    counts: dict[str, int] = {}

    def tick(name, t0):
        timings[name] = round(time.perf_counter() - t0, 4)
        return time.perf_counter()

    t = time.perf_counter()
    warnings, quality, smear = assess_pair(left_rgb, right_rgb, params.quality, return_masks=True)
    t = tick("quality", t)
    sg, rect, left_r, right_r = _rectify_stage(left_rgb, right_rgb, calib, params)
    t = tick("rectify", t)
    disp, lo, num = _disparity_stage(left_r, right_r, sg, rect, params, smear)
    t = tick("disparity", t)
    grid = _choose_grid(disp, calib, rect, params, _check_mask(mask, left_rgb))
    counts["step_px"] = int(grid.step)
    counts["working_width_px"] = int(round(calib.image_size[0] * sg.scale))
    counts["grid"] = int(grid.inside.sum())
    counts["matched"] = int(grid.good.sum())
    points_all = _reproject_stage(grid, rect)
    t = tick("reproject", t)
    idx = _cleanup_stage(points_all, grid, rect, params.cleanup, counts)
    t = tick("cleanup", t)
    points, px = points_all[idx], grid.pixels[idx]

    colors = left_rgb[px[:, 1].astype(int), px[:, 0].astype(int)].astype(np.uint8)
    valid_fraction = len(idx) / max(1, counts["grid"])
    if valid_fraction < params.min_valid_fraction:
        warnings.append("low_valid_fraction")
    if not len(idx):
        warnings.append("no_points")
    timings["total"] = round(time.perf_counter() - t_all, 4)
    f = 1.0 / rect.scale
    rec = Reconstruction(
        points=points,
        colors=colors,
        pixels=px,
        faces=np.zeros((0, 3), np.int32),
        uv=image_uv(px, calib.image_size),
        valid_fraction=float(valid_fraction),
        warnings=warnings,
        counts=counts,
        timings_s=timings,
        quality=quality,
        disparity_range_px=(lo * f, (lo + num - 1) * f),
        image_size=(int(calib.image_size[0]), int(calib.image_size[1])),
    )
    return mesh_surface(rec, params) if mesh else rec
