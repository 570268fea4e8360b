"""The MR image for display, resampled onto a patient-LPS-aligned grid around the models (``docs/viewer.md``).

Only pixel values and geometry are kept: no DICOM header, so no patient identifiers.

File layout (``preop/mri/volume.u8``): unsigned bytes, C order ``[z, y, x]``
(x fastest), x along patient L, y along P, z along S; voxel ``(x, y, z)`` has its
centre at ``origin_lps_mm + spacing_mm * (x, y, z)``.  The geometry goes into
``preop.json`` under ``mri_volume`` (:func:`display_volume`).
"""

from __future__ import annotations

import numpy as np

from ..log import get_logger

log = get_logger(__name__)

__all__ = ["resample_to_lps_grid", "window_to_uint8", "display_volume"]

#: Voxel budget of the exported volume (bytes on the wire before compression).
MAX_VOXELS = 2_000_000
#: Margin around the models' bounding box (mm): enough context to recognise the anatomy.
MARGIN_MM = 20.0


def resample_to_lps_grid(values, T_voxel_to_lps, lo_lps, hi_lps, spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Trilinear resampling of *values* ``[i, j, k]`` onto an isotropic LPS-aligned grid covering ``[lo, hi]``.

    Returns ``(grid (nz, ny, nx) float32, origin)``: the values at ``origin + spacing * (x, y, z)``
    (0 outside the image), and the LPS mm of grid voxel ``(0, 0, 0)`` (= *lo_lps*).
    """
    from scipy.ndimage import map_coordinates

    lo = np.asarray(lo_lps, float)
    n = np.maximum(1, np.floor((np.asarray(hi_lps, float) - lo) / spacing_mm).astype(int) + 1)
    axes = [lo[d] + spacing_mm * np.arange(n[d]) for d in range(3)]
    Z, Y, X = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    lps = np.stack([X.ravel(), Y.ravel(), Z.ravel(), np.ones(X.size)])
    ijk = (np.linalg.inv(np.asarray(T_voxel_to_lps, float)) @ lps)[:3]
    grid = map_coordinates(np.asarray(values, np.float32), ijk, order=1, mode="constant", cval=0.0)
    return grid.reshape(n[2], n[1], n[0]).astype(np.float32), lo


def window_to_uint8(grid: np.ndarray, percentiles=(0.5, 99.5)) -> tuple[np.ndarray, tuple[float, float]]:
    """Map the image's intensity window (percentiles of the non-zero voxels) to 0..255."""
    inside = grid[grid > 0]
    if inside.size == 0:
        return np.zeros(grid.shape, np.uint8), (0.0, 1.0)
    lo, hi = (float(v) for v in np.percentile(inside, percentiles))
    hi = hi if hi > lo else lo + 1.0
    out = np.clip((grid - lo) * (255.0 / (hi - lo)), 0, 255)
    return np.round(out).astype(np.uint8), (lo, hi)


def display_volume(
    values, T_voxel_to_lps, meshes: dict, *, margin_mm: float = MARGIN_MM, max_voxels: int = MAX_VOXELS
) -> tuple[np.ndarray, dict]:
    """The MR image *values* ``[i, j, k]`` resampled and windowed around *meshes* (LPS mm, plus *margin_mm*).

    Returns the bytes grid ``(nz, ny, nx)`` uint8 (``preop/mri/volume.u8``) and its geometry
    (``preop.json``'s ``mri_volume`` entry); the spacing is the finest acquired one (at
    least 0.5 mm), coarsened until the grid has at most *max_voxels*.
    """
    T = np.asarray(T_voxel_to_lps, float)
    allv = np.vstack([np.asarray(v, float) for v, _ in meshes.values()])
    lo, hi = allv.min(axis=0) - margin_mm, allv.max(axis=0) + margin_mm
    acquired = [float(np.linalg.norm(T[:3, k])) for k in range(3)]
    spacing = max(min(acquired), 0.5)
    while np.prod(np.floor((hi - lo) / spacing) + 1) > max_voxels:
        spacing *= 1.1
    grid, origin = resample_to_lps_grid(values, T, lo, hi, spacing)
    u8, window = window_to_uint8(grid)
    log.debug("MR volume for the viewer: %s voxels at %.2f mm", u8.shape[::-1], spacing)
    nz, ny, nx = u8.shape
    geometry = {
        "file": "mri/volume.u8",
        "dtype": "uint8",
        "order": "C [z, y, x], x fastest",
        "axes": "x = patient left (L), y = posterior (P), z = superior (S)",
        "size_xyz": [int(nx), int(ny), int(nz)],
        "origin_lps_mm": [round(float(v), 4) for v in origin],
        "spacing_mm": round(float(spacing), 4),
        "window": [round(float(v), 3) for v in window],
        "frame": "DICOM patient LPS, mm",
    }
    return u8, geometry
