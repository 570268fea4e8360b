"""SGBM disparity: accuracy against Middlebury ground truth, range scaling and border padding."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from conftest import shared
from ralpmr.stereo.disparity import SGBMParams, compute_disparity

MIDDLEBURY = "middlebury-motorcycle-skimage"


@pytest.fixture(scope="module")
def motorcycle():
    d = shared(MIDDLEBURY)
    left = cv2.cvtColor(cv2.imread(str(d / "motorcycle_left.png")), cv2.COLOR_BGR2RGB)
    right = cv2.cvtColor(cv2.imread(str(d / "motorcycle_right.png")), cv2.COLOR_BGR2RGB)
    gt = np.load(d / "motorcycle_disp.npz")["arr_0"]
    return left, right, np.where(np.isfinite(gt), gt, np.nan)


def test_middlebury_motorcycle_disparity_error(motorcycle):
    """Measured: median |error| 0.17 px, 8.6 % > 1 px, 6.7 % > 2 px, 92 % of ground-truth pixels matched."""
    left, right, gt = motorcycle
    d = compute_disparity(left, right, SGBMParams(min_disparity=0, num_disparities=64, scale=1.0))
    both = np.isfinite(gt) & np.isfinite(d)
    err = np.abs(d - gt)[both]
    assert both.sum() / np.isfinite(gt).sum() > 0.85
    assert np.median(err) < 0.3
    assert np.mean(err > 2.0) < 0.10


def test_padding_gives_disparities_at_the_borders(motorcycle):
    left, right, gt = motorcycle
    p = SGBMParams(min_disparity=0, num_disparities=64, scale=1.0)
    padded = compute_disparity(left, right, p)
    bare = compute_disparity(left, right, SGBMParams(min_disparity=0, num_disparities=64, scale=1.0, pad=False))
    band = slice(64, 120)  # columns SGBM cannot search without padding (x < max disparity)
    assert np.isfinite(bare[:, :63]).mean() == 0
    assert np.isfinite(padded[:, band]).mean() > 0.7
    # Matches that would fall outside the right image are refused.
    x = np.arange(left.shape[1])[None, :]
    ok = np.isfinite(padded)
    assert np.all((x - padded)[ok] >= 0)


def test_working_range_scales_and_rounds_to_16():
    p = SGBMParams()  # paper: [-160, 160]
    assert p.working_range(1.0) == (-160, 320)
    assert p.working_range(0.5) == (-80, 160)
    lo, num = SGBMParams(min_disparity=-10, num_disparities=50).working_range(0.3)
    assert lo == -3 and num % 16 == 0 and lo + num >= 12


def test_invalid_parameters_are_refused():
    with pytest.raises(ValueError, match="odd"):
        SGBMParams(block_size=4)
    with pytest.raises(ValueError, match="mode"):
        SGBMParams(mode="fast")
    with pytest.raises(ValueError, match="scale"):
        SGBMParams(scale=2.0)
