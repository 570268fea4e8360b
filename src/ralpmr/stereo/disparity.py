"""Semi-global block matching (Hirschmüller) on a rectified pair, every parameter configurable.

Disparities are given in *full-resolution* pixels in :class:`SGBMParams`
(the paper's range is [-160, 160]); when SGBM runs on images shrunk by ``scale``
the range is scaled with them.  The pair is padded on both sides so that the
``max_disparity`` columns at the left edge and ``-min_disparity`` columns at the
right edge, which SGBM cannot search, still get a disparity; matches that fall
outside the right image are then invalidated.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

_MODES = {
    "sgbm": "STEREO_SGBM_MODE_SGBM",
    "hh": "STEREO_SGBM_MODE_HH",
    "sgbm_3way": "STEREO_SGBM_MODE_SGBM_3WAY",
    "hh4": "STEREO_SGBM_MODE_HH4",
}


@dataclass
class SGBMParams:
    """``cv2.StereoSGBM`` settings.

    Attributes
    ----------
    min_disparity, num_disparities : search range in full-resolution pixels
        (paper: [-160, 160] → ``-160, 320``); scaled with ``scale`` and rounded out
        to a multiple of 16
    block_size : matched block size (odd, working pixels)
    p1, p2 : smoothness penalties; ``None`` → ``8·c·b²`` and ``32·c·b²`` (c channels, b block size)
    disp12_max_diff : left-right consistency tolerance (working px; < 0 disables)
    pre_filter_cap, uniqueness_ratio, speckle_window_size, speckle_range : as in OpenCV
        (``speckle_range`` in disparity px; OpenCV's value is 16× this)
    mode : ``"sgbm"`` (5 paths), ``"sgbm_3way"`` (fast), ``"hh"`` (8 paths), ``"hh4"``
    scale : working resolution (1 = calibration resolution)
    color : match on RGB instead of grey
    pad : pad the pair so the borders get disparities
    """

    min_disparity: int = -160
    num_disparities: int = 320
    block_size: int = 5
    p1: int | None = None
    p2: int | None = None
    disp12_max_diff: int = 1
    pre_filter_cap: int = 63
    uniqueness_ratio: int = 10
    speckle_window_size: int = 100
    speckle_range: int = 2
    mode: str = "sgbm_3way"
    scale: float = 0.5
    color: bool = False
    pad: bool = True

    def __post_init__(self):
        if self.num_disparities <= 0:
            raise ValueError(f"num_disparities must be positive, got {self.num_disparities}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"block_size must be odd and positive, got {self.block_size}")
        if self.mode not in _MODES:
            raise ValueError(f"mode must be one of {sorted(_MODES)}, got {self.mode!r}")
        if not 0.05 <= self.scale <= 1.0:
            raise ValueError(f"scale must be in [0.05, 1], got {self.scale}")

    def to_dict(self) -> dict:
        return asdict(self)

    def working_range(self, scale: float | None = None) -> tuple[int, int]:
        """(min_disparity, num_disparities) in working pixels at *scale* (default ``self.scale``)."""
        s = self.scale if scale is None else scale
        lo = math.floor(self.min_disparity * s)
        hi = math.ceil((self.min_disparity + self.num_disparities) * s)
        num = max(16, int(math.ceil((hi - lo) / 16.0)) * 16)
        return lo, num


def make_matcher(params: SGBMParams, channels: int, min_disparity: int, num_disparities: int):
    """A configured ``cv2.StereoSGBM`` for working-pixel range ``[min, min + num)``."""
    import cv2

    b = params.block_size
    p1 = params.p1 if params.p1 is not None else 8 * channels * b * b
    p2 = params.p2 if params.p2 is not None else 32 * channels * b * b
    return cv2.StereoSGBM.create(
        minDisparity=int(min_disparity),
        numDisparities=int(num_disparities),
        blockSize=b,
        P1=int(p1),
        P2=int(max(p2, p1 + 1)),
        disp12MaxDiff=int(params.disp12_max_diff),
        preFilterCap=int(params.pre_filter_cap),
        uniquenessRatio=int(params.uniqueness_ratio),
        speckleWindowSize=int(params.speckle_window_size),
        speckleRange=int(params.speckle_range) * 16 if params.speckle_window_size > 0 else 0,
        mode=getattr(cv2, _MODES[params.mode]),
    )


def compute_disparity(
    left: np.ndarray,
    right: np.ndarray,
    params: SGBMParams,
    min_disparity: int | None = None,
    num_disparities: int | None = None,
) -> np.ndarray:
    """Disparity (float32, working px, NaN = none) of a rectified pair, ``left[y, x] ↔ right[y, x − d]``.

    The range defaults to ``params.working_range()``; pass *min_disparity* /
    *num_disparities* (working px) to search a narrower one.
    """
    import cv2

    if not params.color and left.ndim == 3:
        left = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
        right = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    if min_disparity is None or num_disparities is None:
        lo, num = params.working_range()
    else:
        lo, num = int(min_disparity), int(num_disparities)
    hi = lo + num - 1
    h, w = left.shape[:2]
    pad_l = max(0, hi) if params.pad else 0
    pad_r = max(0, -lo) if params.pad else 0
    if pad_l or pad_r:
        left_p = cv2.copyMakeBorder(left, 0, 0, pad_l, pad_r, cv2.BORDER_REPLICATE)
        right_p = cv2.copyMakeBorder(right, 0, 0, pad_l, pad_r, cv2.BORDER_REPLICATE)
    else:
        left_p, right_p = left, right
    channels = 1 if left.ndim == 2 else left.shape[2]
    raw = make_matcher(params, channels, lo, num).compute(left_p, right_p)
    raw = raw[:, pad_l : pad_l + w]
    disp = raw.astype(np.float32) / 16.0
    disp[raw < (lo - 1) * 16 + 1] = np.nan  # OpenCV marks "no match" as (min_disparity − 1)·16
    # A match in the padding is a guess about pixels the right camera never saw.
    xr = np.arange(w, dtype=np.float32)[None, :] - disp
    disp[(xr < 0) | (xr > w - 1)] = np.nan
    return disp
